//! Endpoint ids of the drives' watchdog properties, per firmware version and board.
//!
//! ODrive v0.6 firmware numbers its properties in a `flat_endpoints.json` per firmware
//! version **and** board (the same property has another id on an S1 and a Micro running the
//! same firmware), and the drive answers RxSdo writes at any id: a write meant for
//! `watchdog_timeout` at another board's id sets some other property. So kprl writes only
//! after both drives' Get_Version answer (board and firmware) matches the ids' own.
//!
//! The known ids below are quoted from `flat_endpoints.json` files of those versions (the
//! board from `hw_version`: product line 5 is the S1, 6 the Micro, 4 the Pro; `odrive` PyPI
//! package 0.6.11.post1, `odrive/hw_version.py`). No file for an ODrive Pro was available:
//! for a Pro, or any other version, take the ids from the drive's own file (odrivetool
//! saves it) and put them in the config (`can.watchdog_timeout_endpoint`,
//! `can.enable_watchdog_endpoint`).

/// One firmware build's watchdog endpoint ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KnownFirmware {
    /// The board, as a person says it.
    pub board: &'static str,
    /// Get_Version's `(hw_major, hw_minor, hw_variant)`.
    pub hardware: [u8; 3],
    /// Get_Version's `(fw_major, fw_minor, fw_revision)`.
    pub firmware: [u8; 3],
    /// `axis0.config.watchdog_timeout` (float, seconds).
    pub watchdog_timeout: u16,
    /// `axis0.config.enable_watchdog` (bool).
    pub enable_watchdog: u16,
    /// Where the ids were read: repository, path and commit of the `flat_endpoints.json`.
    pub source: &'static str,
}

/// The ids kprl knows, quoted from each version's `flat_endpoints.json`.
pub const KNOWN_FIRMWARE: &[KnownFirmware] = &[
    known("ODrive S1", [5, 2, 0], [0, 6, 9], (208, 209),
        "github.com/bnlerner/beachbot env/motor_configs/flat_endpoints.json @ bdc13baf (fw 0.6.9, hw 5.2.0, crc 64523)"),
    known("ODrive S1", [5, 2, 0], [0, 6, 10], (213, 214),
        "github.com/Robbuss/odrive-can backend/joints/odrive/config/flat_endpoints.json @ 032df4fa (fw 0.6.10, hw 5.2.0, crc 33632)"),
    known("ODrive S1", [5, 2, 0], [0, 6, 11], (233, 234),
        "github.com/AwokeKnowing/anglerdroid anglerdroidv2/flat_endpoints.json @ 145f4020 (fw 0.6.11-1, hw 5.2.0, crc 52326)"),
    known("ODrive Micro", [6, 2, 0], [0, 6, 10], (200, 201),
        "github.com/SlimeVR/SlimeVR-Testing-Gyro flat_endpoints.json @ d399a03c (fw 0.6.10, hw 6.2.0, crc 40541)"),
];

/// One row of [`KNOWN_FIRMWARE`]: `ids` is (`watchdog_timeout`, `enable_watchdog`).
const fn known(
    board: &'static str,
    hardware: [u8; 3],
    firmware: [u8; 3],
    ids: (u16, u16),
    source: &'static str,
) -> KnownFirmware {
    KnownFirmware {
        board,
        hardware,
        firmware,
        watchdog_timeout: ids.0,
        enable_watchdog: ids.1,
        source,
    }
}

/// The known ids of `firmware` on `hardware`, if kprl has them.
pub fn lookup(hardware: [u8; 3], firmware: [u8; 3]) -> Option<&'static KnownFirmware> {
    KNOWN_FIRMWARE
        .iter()
        .find(|k| k.hardware == hardware && k.firmware == firmware)
}

/// `major.minor.revision`.
pub fn version_text(v: [u8; 3]) -> String {
    format!("{}.{}.{}", v[0], v[1], v[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_entry_per_board_and_version_and_ids_differ_across_boards() {
        for (i, a) in KNOWN_FIRMWARE.iter().enumerate() {
            for b in &KNOWN_FIRMWARE[i + 1..] {
                assert!(
                    !(a.hardware == b.hardware && a.firmware == b.firmware),
                    "{a:?} twice"
                );
            }
        }
        // The reason the board is checked: same firmware, other ids.
        let s1 = lookup([5, 2, 0], [0, 6, 10]).unwrap();
        let micro = lookup([6, 2, 0], [0, 6, 10]).unwrap();
        assert_ne!(s1.watchdog_timeout, micro.watchdog_timeout);
        assert_eq!((s1.watchdog_timeout, s1.enable_watchdog), (213, 214));
        assert!(
            lookup([4, 4, 58], [0, 6, 10]).is_none(),
            "no Pro file is known"
        );
    }
}
