//! encoder (in progress)
