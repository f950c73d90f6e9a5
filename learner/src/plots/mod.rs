//! Pictures: the figure grid (PNG and SVG) and a run's training figures. It draws what
//! it is given and needs no other part of the learner (`render`, which evaluates an
//! episode to draw it, sits beside `eval`).

pub mod ablation;
pub mod figures;
pub mod report;
