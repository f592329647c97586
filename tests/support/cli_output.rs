//! What the command-line tests of both packages (`tests/cli.rs`, `train/tests/cli.rs`) read
//! from a finished process, and how they skip without the XFeat files.
#![allow(dead_code)]

use std::process::Output;

/// Skips with a message, or fails under `KPRL_REQUIRE_XFEAT=1` (CI).
pub fn skip_xfeat(why: &str) {
    if std::env::var("KPRL_REQUIRE_XFEAT").as_deref() == Ok("1") {
        panic!("KPRL_REQUIRE_XFEAT=1 but {why}");
    }
    eprintln!("SKIPPED: {why}");
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}
