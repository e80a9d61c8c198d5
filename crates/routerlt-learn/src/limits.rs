//! Upper bounds on every size a config file or a flag can name.
//!
//! Configs and flags come from files users move between machines and from command lines typed by hand: a typo
//! (`d_model: 40000`, `--batch-size 100000000`) must be an error naming the field, never an allocation abort or an
//! OOM kill. The bounds are far above anything the benchmark uses (its largest width is 256) and are documented in
//! `docs/bad-input.md`.

use crate::Error;

/// Largest width (d_model, d_ff, hidden units, tokens, keypoints, …) any model config may name. Configs come from
/// files users move between machines: a typo must be an error naming the field, not an allocation abort.
pub const MAX_WIDTH: usize = 8192;
/// Largest number of layers of a stack.
pub const MAX_LAYERS: usize = 64;
/// Largest vocabulary.
pub const MAX_VOCAB: usize = 1 << 20;
/// Largest parameter count of any one model (f32: 1 GiB of weights; training holds ≈ 4× that with Adam).
pub const MAX_PARAMS: usize = 1 << 28;

/// Largest mini-batch of any trainer.
pub const MAX_BATCH: usize = 1 << 16;

/// Refuse a model of more than [`MAX_PARAMS`] parameters (counted on its lazy skeleton, so nothing is allocated).
pub fn check_param_budget(params: usize) -> Result<(), Error> {
    if params > MAX_PARAMS {
        return Err(Error::TooManyParams { params, max: MAX_PARAMS });
    }
    Ok(())
}

/// The first of `(value, maximum, field)` whose value exceeds its maximum, as the error naming the field.
pub fn check_at_most(sizes: &[(usize, usize, &str)]) -> Result<(), Error> {
    match sizes.iter().find(|(v, max, _)| v > max) {
        Some(&(value, max, field)) => Err(Error::TooLarge { field: field.to_string(), value, max }),
        None => Ok(()),
    }
}
