//! Wiring shared by the kprl binaries: exit codes, building the extractor and policy named
//! in the config, and the run summary. Binaries stay thin; libraries stay free of CLI code.

pub mod bench;
pub mod eval;
pub mod exit;
pub mod live;
pub mod match_range;
pub mod model_check;
pub mod pbvs_harness;
pub mod pbvs_pose_error;
pub mod record;
pub mod replay;
pub mod robot_io;
pub mod rt;
pub mod summary;
pub mod trace;
pub mod via_can;
pub mod wiring;
pub mod xfeat_files;
