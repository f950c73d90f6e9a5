//! `skein monitor` and `skein status`: a terminal dashboard (ratatui) and a one-shot
//! summary, both readers of a run's `stats` service that may attach and leave at any
//! time. The state ([`MonitorState`]) is fed records; the view ([`draw`]) renders it, so
//! both are tested without a terminal (ratatui's TestBackend); the reader attaches to a
//! run.

pub mod reader;
pub mod state;
pub mod view;

pub use reader::{StatsReader, monitor, monitor_until, pick_run, status};
pub use state::{HUNG_AFTER, MonitorState, SILENT_AFTER, Status, WorkerRow};
pub use view::draw;
