//! specialist (in progress)
