//! The experiment pipeline: method names, evaluation of every method through the one runtime, reports, plots
//! and the cached, resumable stage runner behind `reproduce` and `demo`.

pub mod collect;
pub mod components;
pub mod demos;
pub mod entries;
pub mod eval;
pub mod evaluate;
pub mod figures;
pub mod method;
pub mod plots;
pub mod privileged;
pub mod profile;
pub mod report;
pub mod reproduce;
pub mod run_dir;
pub mod stages;
pub mod train;
