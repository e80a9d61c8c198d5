//! The training stages, each a typed configuration and a `run`: the command-line flags of `routerlt train …`
//! convert into these configurations, and `reproduce` builds them from its profile.

pub mod encoder;
pub mod router;
pub mod specialist;
pub mod vla;
