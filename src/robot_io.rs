//! Config → driver settings, and goal-image loading, shared by the robot and `--via-can`
//! paths of `kprl-run`.

use anyhow::{bail, Context as _, Result};
use core::time::Duration;
use drivers::camera::convert::{crop_resize_rgb, mjpeg_to_rgb};
use drivers::odrive::endpoints::{self, version_text, KNOWN_FIRMWARE};
use drivers::odrive::{
    DriveGeometry, DriveWatchdogSetup, OdriveConfig, ProtocolVersion, SimFirmware,
    WatchdogEndpoints,
};
use runtime::config::{Config, OdriveProtocol};
use runtime::msg::Frame;
use std::path::Path;

/// ODrive drive-base settings from the `[robot]` and `[can]` tables.
pub fn odrive_config(cfg: &Config) -> OdriveConfig {
    let (r, c) = (&cfg.robot, &cfg.can);
    OdriveConfig {
        left_node: c.left_node_id as u8,
        right_node: c.right_node_id as u8,
        geometry: DriveGeometry {
            wheel_radius_m: r.wheel_radius_m,
            track_width_m: r.track_width_m,
            invert_left: false,
            invert_right: c.right_inverted,
        },
        max_wheel_speed_mps: r.max_wheel_speed_mps,
        protocol: match c.protocol {
            OdriveProtocol::V06 => ProtocolVersion::V0_6,
            OdriveProtocol::V05 => ProtocolVersion::V0_5,
        },
        command_period: Duration::from_secs_f64(1.0 / c.command_rate_hz as f64),
        heartbeat_timeout: Duration::from_millis(c.heartbeat_timeout_ms as u64),
        stop_settle_timeout: Duration::from_millis(c.stop_settle_ms as u64),
        flush_link_on_bus_off: c.flush_link_on_bus_off,
        ..OdriveConfig::default()
    }
}

/// Where the drives are, for [`drive_watchdog_setup`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Drives {
    /// Real ODrives: the endpoint ids come from the config, or from kprl's table of known
    /// builds for the configured firmware and board.
    Robot,
    /// kprl's simulated ODrives: without ids in the config, those of the build they emulate
    /// ([`SimFirmware::S1_0_6_10`]) are used.
    Simulated,
}

/// How start-up handles the drives' own watchdog, from `[can]`, plus a line saying what
/// was chosen. Refuses (a config error, exit 2) what cannot protect a robot: v0.6 without
/// the firmware version and both endpoint ids, v0.5 without `watchdog_preconfigured`.
pub fn drive_watchdog_setup(cfg: &Config, drives: Drives) -> Result<(DriveWatchdogSetup, String)> {
    let c = &cfg.can;
    let timeout = Duration::from_millis(c.drive_watchdog_ms as u64);
    match c.protocol {
        OdriveProtocol::V05 => {
            if !c.watchdog_preconfigured {
                bail!(
                    "can.protocol = \"odrive-v0.5\": CAN Simple v0.5 cannot write the drives' \
                     watchdog, so nothing would stop the wheels if kprl-run were killed or hung. \
                     Configure it on each axis over USB first (odrivetool: \
                     odrv0.axisN.config.watchdog_timeout = {:.3}; \
                     odrv0.axisN.config.enable_watchdog = True; odrv0.save_configuration()), \
                     then acknowledge with can.watchdog_preconfigured = true",
                    timeout.as_secs_f64()
                );
            }
            Ok((
                DriveWatchdogSetup::Unmanaged,
                "drive watchdog: v0.5 firmware cannot be written over CAN; configured over USB \
                 beforehand (can.watchdog_preconfigured = true, the operator's acknowledgement)"
                    .into(),
            ))
        }
        OdriveProtocol::V06 => {
            let hardware = cfg.hardware_version();
            let ids = (
                cfg.firmware_version(),
                u16::try_from(c.watchdog_timeout_endpoint).ok(),
                u16::try_from(c.enable_watchdog_endpoint).ok(),
            );
            let known = || {
                KNOWN_FIRMWARE
                    .iter()
                    .map(|k| {
                        format!(
                            "{} {} (hardware_version {:?})",
                            k.board,
                            version_text(k.firmware),
                            version_text(k.hardware)
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let (endpoints, from) = match ids {
                (Some(_), Some(_), Some(_)) if drives == Drives::Robot && hardware.is_none() => {
                    bail!(
                        "can.watchdog_timeout_endpoint / can.enable_watchdog_endpoint are given \
                         without can.hardware_version: ids belong to one board as well as one \
                         firmware (an S1's name other properties on a Micro), so start-up checks \
                         the board the drives report before writing. Set can.hardware_version \
                         to the board's hw_version as odrivetool shows it (e.g. \"5.2.0\" for \
                         an ODrive S1, \"4.4.58\" for a Pro v4.4-58V)"
                    );
                }
                (Some(firmware), Some(watchdog_timeout), Some(enable_watchdog)) => (
                    WatchdogEndpoints {
                        firmware,
                        hardware,
                        watchdog_timeout,
                        enable_watchdog,
                    },
                    "from the config".to_string(),
                ),
                (Some(firmware), None, None) if hardware.is_some() => {
                    let hw = hardware.unwrap_or_default();
                    let Some(k) = endpoints::lookup(hw, firmware) else {
                        bail!(
                            "can.firmware_version = {:?} on can.hardware_version = {:?}: kprl does \
                             not know this build's endpoint ids (it knows {}). Set \
                             can.watchdog_timeout_endpoint / can.enable_watchdog_endpoint to the \
                             ids of axis0.config.watchdog_timeout and axis0.config.enable_watchdog \
                             in the drive's flat_endpoints.json",
                            c.firmware_version,
                            c.hardware_version,
                            known()
                        );
                    };
                    (
                        WatchdogEndpoints {
                            firmware,
                            hardware: Some(k.hardware),
                            watchdog_timeout: k.watchdog_timeout,
                            enable_watchdog: k.enable_watchdog,
                        },
                        format!("kprl's table: {}", k.board),
                    )
                }
                (None, None, None) if drives == Drives::Simulated && hardware.is_none() => (
                    SimFirmware::S1_0_6_10.endpoints(),
                    "the simulated drives' build, an ODrive S1".to_string(),
                ),
                _ => bail!(
                    "can.protocol = \"odrive-v0.6\": kprl-run writes the drives' watchdog \
                     (can.drive_watchdog_ms) over RxSdo and reads it back before arming, and the \
                     endpoint ids differ between firmware versions and boards. Set \
                     can.firmware_version (e.g. \"0.6.10\"; odrivetool shows fw_version) and \
                     either can.hardware_version for a build kprl knows ({}), or \
                     can.watchdog_timeout_endpoint / can.enable_watchdog_endpoint to the ids of \
                     axis0.config.watchdog_timeout and axis0.config.enable_watchdog in that \
                     version's flat_endpoints.json (got firmware {:?}, hardware {:?}, ids {} / {})",
                    known(),
                    c.firmware_version,
                    c.hardware_version,
                    c.watchdog_timeout_endpoint,
                    c.enable_watchdog_endpoint
                ),
            };
            let board = endpoints
                .hardware
                .map(|h| format!(", board {}", version_text(h)))
                .unwrap_or_default();
            Ok((
                DriveWatchdogSetup::Configure { timeout, endpoints },
                format!(
                    "drive watchdog: {} ms written over RxSdo and read back at start-up \
                     (firmware {}{board}, endpoint ids {} / {}, {from})",
                    c.drive_watchdog_ms,
                    version_text(endpoints.firmware),
                    endpoints.watchdog_timeout,
                    endpoints.enable_watchdog
                ),
            ))
        }
    }
}

/// Loads a goal photo (PNG or JPEG), centre-crops it to the model's aspect ratio and resizes
/// it to `width x height` RGB8 — the same conversion the camera path applies.
pub fn load_goal_image(path: &Path, width: u32, height: u32) -> Result<Frame> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading goal image {}", path.display()))?;
    let (rgb, w, h) = if bytes.starts_with(b"\x89PNG") {
        decode_png(&bytes).with_context(|| format!("decoding PNG goal image {}", path.display()))?
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        let (w, h) = jpeg_size(&bytes)
            .with_context(|| format!("{}: cannot read JPEG dimensions", path.display()))?;
        let mut rgb = vec![0; w as usize * h as usize * 3];
        mjpeg_to_rgb(&bytes, w, h, &mut rgb)
            .map_err(|e| anyhow::anyhow!("decoding JPEG goal image {}: {e}", path.display()))?;
        (rgb, w, h)
    } else {
        bail!(
            "{}: not a PNG or JPEG file; give the goal photo as .png or .jpg",
            path.display()
        );
    };
    let mut frame = Frame::new(width, height);
    crop_resize_rgb(&rgb, w, h, &mut frame.rgb, width, height);
    Ok(frame)
}

fn decode_png(bytes: &[u8]) -> Result<(Vec<u8>, u32, u32)> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info()?;
    let mut buf = vec![0; reader.output_buffer_size().context("PNG too large")?];
    let info = reader.next_frame(&mut buf)?;
    let (w, h) = (info.width, info.height);
    let px = (w * h) as usize;
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf[..px * 3].to_vec(),
        png::ColorType::Rgba => buf[..px * 4]
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf[..px * 2]
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        png::ColorType::Indexed => bail!("indexed PNG was not expanded"),
    };
    Ok((rgb, w, h))
}

/// Width and height from a JPEG's SOFn marker.
fn jpeg_size(b: &[u8]) -> Option<(u32, u32)> {
    let mut i = 2;
    while i + 9 < b.len() {
        if b[i] != 0xFF {
            i += 1;
            continue;
        }
        let marker = b[i + 1];
        let len = u16::from_be_bytes([b[i + 2], b[i + 3]]) as usize;
        if matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC) {
            let h = u16::from_be_bytes([b[i + 5], b[i + 6]]) as u32;
            let w = u16::from_be_bytes([b[i + 7], b[i + 8]]) as u32;
            return (w > 0 && h > 0).then_some((w, h));
        }
        i += 2 + len;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn can_config(text: &str) -> Config {
        Config::from_toml_str(text, "test").unwrap()
    }

    fn endpoints_of(setup: DriveWatchdogSetup) -> WatchdogEndpoints {
        match setup {
            DriveWatchdogSetup::Configure { endpoints, .. } => endpoints,
            other => panic!("not configured: {other:?}"),
        }
    }

    #[test]
    fn a_known_build_needs_only_its_firmware_and_board() {
        let cfg =
            can_config("[can]\nfirmware_version = \"0.6.10\"\nhardware_version = \"5.2.0\"\n");
        let (setup, note) = drive_watchdog_setup(&cfg, Drives::Robot).unwrap();
        let e = endpoints_of(setup);
        assert_eq!((e.watchdog_timeout, e.enable_watchdog), (213, 214));
        assert_eq!(e.hardware, Some([5, 2, 0]));
        assert!(note.contains("ODrive S1"), "{note}");
        // The simulated drives are that build.
        let (setup, _) = drive_watchdog_setup(&Config::default(), Drives::Simulated).unwrap();
        assert_eq!(endpoints_of(setup), e);
    }

    #[test]
    fn an_unknown_build_or_missing_keys_are_refused_naming_what_to_set() {
        // An ODrive Pro (4.4.58): no Pro file was available, so kprl has no ids for it.
        let cfg =
            can_config("[can]\nfirmware_version = \"0.6.10\"\nhardware_version = \"4.4.58\"\n");
        let e = drive_watchdog_setup(&cfg, Drives::Robot)
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not know this build"), "{e}");
        assert!(e.contains("ODrive S1 0.6.10"), "{e}");
        assert!(e.contains("can.watchdog_timeout_endpoint"), "{e}");
        let e = drive_watchdog_setup(&Config::default(), Drives::Robot)
            .unwrap_err()
            .to_string();
        assert!(e.contains("can.firmware_version"), "{e}");
        assert!(e.contains("can.hardware_version"), "{e}");
        // Explicit ids win; on a robot only with the board they belong to.
        let ids = "[can]\nfirmware_version = \"0.6.10\"\nwatchdog_timeout_endpoint = 17\nenable_watchdog_endpoint = 18\n";
        let e = drive_watchdog_setup(&can_config(ids), Drives::Robot)
            .unwrap_err()
            .to_string();
        assert!(e.contains("can.hardware_version"), "{e}");
        let cfg = can_config(&format!("{ids}hardware_version = \"4.4.58\"\n"));
        let (setup, _) = drive_watchdog_setup(&cfg, Drives::Robot).unwrap();
        let e = endpoints_of(setup);
        assert_eq!(
            (e.watchdog_timeout, e.enable_watchdog, e.hardware),
            (17, 18, Some([4, 4, 58]))
        );
    }

    #[test]
    fn v05_runs_only_with_the_operators_acknowledgement_that_usb_configured_the_watchdog() {
        let cfg = can_config("[can]\nprotocol = \"odrive-v0.5\"\n");
        for drives in [Drives::Robot, Drives::Simulated] {
            let e = drive_watchdog_setup(&cfg, drives).unwrap_err().to_string();
            assert!(e.contains("cannot write the drives' watchdog"), "{e}");
            assert!(e.contains("can.watchdog_preconfigured = true"), "{e}");
            assert!(e.contains("watchdog_timeout = 0.250"), "{e}");
        }
        let cfg = can_config("[can]\nprotocol = \"odrive-v0.5\"\nwatchdog_preconfigured = true\n");
        let (setup, note) = drive_watchdog_setup(&cfg, Drives::Robot).unwrap();
        assert_eq!(setup, DriveWatchdogSetup::Unmanaged);
        assert!(note.contains("acknowledgement"), "{note}");
    }

    #[test]
    fn png_goal_is_loaded_and_resized() {
        let dir = std::env::temp_dir().join(format!("kprl-goal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("goal.png");
        // 64x32 image: left half red, right half blue.
        let (w, h) = (64u32, 32u32);
        let mut data = Vec::new();
        for _y in 0..h {
            for x in 0..w {
                data.extend_from_slice(if x < w / 2 {
                    &[255, 0, 0]
                } else {
                    &[0, 0, 255]
                });
            }
        }
        {
            let f = std::fs::File::create(&p).unwrap();
            let mut enc = png::Encoder::new(f, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header().unwrap().write_image_data(&data).unwrap();
        }
        let f = load_goal_image(&p, 16, 12).unwrap();
        assert_eq!((f.width, f.height), (16, 12));
        assert_eq!(&f.rgb[..3], &[255, 0, 0]);
        let last = f.rgb.len() - 3;
        assert_eq!(&f.rgb[last..], &[0, 0, 255]);
        std::fs::write(dir.join("x.txt"), b"hello").unwrap();
        let e = load_goal_image(&dir.join("x.txt"), 16, 12).unwrap_err();
        assert!(e.to_string().contains("not a PNG or JPEG"), "{e}");
    }
}

/// `CAP_NET_ADMIN`'s bit in the capability sets (linux/capability.h).
const CAP_NET_ADMIN: u32 = 12;

/// Whether this process may take the CAN link down and up (`CAP_NET_ADMIN` in its
/// effective set, read from `/proc/self/status`); `None` where that cannot be read.
pub fn has_cap_net_admin() -> Option<bool> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    cap_eff_has(&status, CAP_NET_ADMIN)
}

fn cap_eff_has(status: &str, bit: u32) -> Option<bool> {
    let hex = status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))?
        .trim();
    let mask = u64::from_str_radix(hex, 16).ok()?;
    Some(mask & (1u64 << bit) != 0)
}

/// The start-up warning when a bus-off cannot be answered with a link flush, if one is due.
pub fn link_flush_warning(cfg: &Config, iface: &str) -> Option<String> {
    if !cfg.can.flush_link_on_bus_off || has_cap_net_admin() != Some(false) {
        return None;
    }
    Some(format!(
        "{iface}: no CAP_NET_ADMIN: after a bus-off the runtime cannot take the link down and \
         up, so setpoints the kernel queued before it go out ahead of the stop when the \
         controller restarts. Grant it (deploy/kprl.service: AmbientCapabilities=CAP_NET_ADMIN) \
         or set can.flush_link_on_bus_off = false to accept that"
    ))
}

#[cfg(test)]
mod cap_tests {
    use super::cap_eff_has;

    #[test]
    fn the_effective_set_is_read_from_proc_status() {
        let root = "Name:\tkprl-run\nCapInh:\t0000000000000000\nCapEff:\t000001ffffffffff\n";
        let user = "CapEff:\t0000000000000000\n";
        let net_admin_only = "CapEff:\t0000000000001000\n";
        assert_eq!(cap_eff_has(root, 12), Some(true));
        assert_eq!(cap_eff_has(user, 12), Some(false));
        assert_eq!(cap_eff_has(net_admin_only, 12), Some(true));
        assert_eq!(cap_eff_has(net_admin_only, 13), Some(false));
        assert_eq!(cap_eff_has("Name:\tx\n", 12), None);
    }
}
