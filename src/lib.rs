//! Wiring shared by the kprl binaries: exit codes, building the extractor and policy named
//! in the config, and the run summary. Binaries stay thin; libraries stay free of CLI code.

pub mod exit;
pub mod robot_io;
pub mod rt;
pub mod summary;
pub mod trace;
pub mod via_can;
pub mod wiring;
