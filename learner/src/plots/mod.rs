//! Pictures: the figure grid (PNG and SVG), a run's training figures, rendered episodes.

pub mod figures;
pub mod render;
pub mod report;
