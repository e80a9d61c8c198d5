//! vla (in progress)
