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

/// serde's `skip_serializing_if` for an option at its default (an unused count, an unset flag): the field is left
/// out of stage keys and reports, so adding an option keeps the keys and files written before it.
pub(crate) fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}
