//! kprl model building and checking.
