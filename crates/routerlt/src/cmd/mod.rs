//! One module per subcommand. Each exposes `Args` (or a `Cmd` enum for groups) and `run`.

pub mod analyze;
pub mod audit;
pub mod bench;
pub mod bench_pendulum;
pub mod bench_torch;
pub mod collect;
pub mod demo;
pub mod demos;
pub mod env;
pub mod eval;
pub mod remote;
pub mod replay;
pub mod reproduce;
pub mod serve;
pub mod stabilize;
pub mod train;
pub mod train_encoder;
pub mod train_router;
pub mod train_specialist;
pub mod train_vla;

/// Largest `--image-size`: the generalist's patch tokens grow with its square.
pub const MAX_IMAGE_SIZE: u64 = routerlt_learn::vla::MAX_IMAGE_SIZE as u64;

/// A flag's parser that accepts only `lo..=hi` (clap names the flag and the range on anything else, exit 2):
/// every size a user types is bounded, so a slip of the keyboard is a usage error, not an allocation abort.
pub(crate) fn bounded<T>(lo: u64, hi: u64) -> clap::builder::RangedU64ValueParser<T>
where
    T: TryFrom<u64> + Clone + Send + Sync + 'static,
    <T as TryFrom<u64>>::Error: std::error::Error + Send + Sync + 'static,
{
    clap::builder::RangedU64ValueParser::<T>::new().range(lo..=hi)
}

pub use routerlt::{UsageError, check_file_out};
