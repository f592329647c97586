//! kprl hardware drivers. See the crate README.
