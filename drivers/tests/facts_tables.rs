//! The codec against the project's facts sheet (`shared/facts/robot-io.md`, "ODrive CAN
//! Simple"), for both firmware tables. The values below are copied from that sheet, not from
//! the codec, so a change in either shows up here.
//!
//! What this can and cannot verify: the sheet gives one command table (ids and payload
//! layouts) and marks only the heartbeat error bits as v0.6. So:
//! - v0.6: every row of the sheet, the test vector and the v0.6 error bits are checked;
//! - v0.5: the rows the sheet gives without a version (ids, Set_Axis_State,
//!   Set_Controller_Mode, Set_Input_Vel incl. the test vector, encoder estimates, bus
//!   voltage/current, Estop, heartbeat axis_error @0 / axis_state @4) are checked to be the
//!   same as v0.6. The v0.5-only differences (heartbeat bytes 5..8, Get_Motor_Error on 0x003,
//!   Clear_Errors without payload, WATCHDOG_TIMER_EXPIRED 0x800, ESTOP_REQUESTED 0x4000) are
//!   NOT in the sheet; the error bits are compared with a third-party v0.5-era crate's table
//!   (odrive-cansimple 0.3.0, `AxisError`) below, and none of it has been run against real
//!   v0.5 firmware here.

use kprl_drivers::can::CanFrame;
use kprl_drivers::odrive::protocol::{Heartbeat, Msg, NodeId, ProtocolVersion};
use kprl_drivers::odrive::Codec;

const BOTH: [ProtocolVersion; 2] = [ProtocolVersion::V0_5, ProtocolVersion::V0_6];

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

/// The sheet's table: (cmd id, name).
const SHEET_IDS: [(u16, &str); 9] = [
    (0x001, "Heartbeat"),
    (0x002, "Estop"),
    (0x003, "Get_Error"),
    (0x007, "Set_Axis_State"),
    (0x009, "Get_Encoder_Estimates"),
    (0x00B, "Set_Controller_Mode"),
    (0x00D, "Set_Input_Vel"),
    (0x017, "Get_Bus_Voltage_Current"),
    (0x018, "Clear_Errors"),
];

#[test]
fn ids_are_node_shl_5_or_cmd_in_both_tables() {
    for v in BOTH {
        let c = Codec::new(v);
        for n in [0u8, 1, 0x3F] {
            for (id, name) in SHEET_IDS {
                let f = c.encode(node(n), &Msg::Request { cmd: id as u8 });
                assert_eq!(f.id(), (n as u16) << 5 | id, "{v:?} {name} node {n}");
                assert!(f.is_remote(), "requests are RTR frames");
            }
        }
    }
}

#[test]
fn version_independent_rows_match_the_sheet_in_both_tables() {
    for v in BOTH {
        let c = Codec::new(v);
        // Test vector: node 1, Set_Input_Vel(-2.5, 0.25) -> 0x02D, 00 00 20 c0 00 00 80 3e.
        let f = c.encode(
            node(1),
            &Msg::SetInputVel {
                vel_rev_s: -2.5,
                torque_ff_nm: 0.25,
            },
        );
        assert_eq!(f.id(), 0x02D, "{v:?}");
        assert_eq!(
            f.data(),
            [0x00, 0x00, 0x20, 0xc0, 0x00, 0x00, 0x80, 0x3e],
            "{v:?}"
        );
        // Set_Axis_State: u32 state, 1 = IDLE, 8 = CLOSED_LOOP_CONTROL.
        for state in [1u32, 8] {
            let f = c.encode(node(0), &Msg::SetAxisState { state });
            assert_eq!(
                (f.id(), f.data()),
                (0x007, &state.to_le_bytes()[..]),
                "{v:?}"
            );
        }
        // Set_Controller_Mode: u32 control_mode (2 = VELOCITY), u32 input_mode (2 = VEL_RAMP).
        let f = c.encode(
            node(0),
            &Msg::SetControllerMode {
                control_mode: 2,
                input_mode: 2,
            },
        );
        assert_eq!(f.data(), [2, 0, 0, 0, 2, 0, 0, 0], "{v:?}");
        // Estop: empty.
        assert_eq!(
            c.encode(node(0), &Msg::Estop).data(),
            [] as [u8; 0],
            "{v:?}"
        );
        // Get_Encoder_Estimates: f32 pos [rev], f32 vel [rev/s].
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&1.5f32.to_le_bytes());
        d[4..].copy_from_slice(&(-0.25f32).to_le_bytes());
        let (n, m) = c.decode(&CanFrame::new(0x029, &d).unwrap()).unwrap();
        assert_eq!(n, node(1));
        assert_eq!(
            m,
            Msg::EncoderEstimates {
                pos_rev: 1.5,
                vel_rev_s: -0.25
            },
            "{v:?}"
        );
        // Get_Bus_Voltage_Current: f32 V, f32 A.
        d[..4].copy_from_slice(&24.0f32.to_le_bytes());
        d[4..].copy_from_slice(&1.25f32.to_le_bytes());
        let (_, m) = c.decode(&CanFrame::new(0x017, &d).unwrap()).unwrap();
        assert_eq!(
            m,
            Msg::BusVoltageCurrent {
                volts: 24.0,
                amps: 1.25
            },
            "{v:?}"
        );
        // Heartbeat: u32 axis_error @0, u8 axis_state @4.
        let hb = [0x20, 0x00, 0x00, 0x01, 8, 0, 0, 0];
        let (_, m) = c.decode(&CanFrame::new(0x001, &hb).unwrap()).unwrap();
        let Msg::Heartbeat(h) = m else {
            panic!("{v:?}: {m:?}")
        };
        assert_eq!((h.axis_error, h.axis_state), (0x0100_0020, 8), "{v:?}");
    }
}

#[test]
fn v06_rows_match_the_sheet() {
    let c = Codec::new(ProtocolVersion::V0_6);
    // Heartbeat: procedure_result @5, bit0 of @6 trajectory_done.
    let (_, m) = c
        .decode(&CanFrame::new(0x001, &[0, 0, 0, 0, 8, 3, 1, 0]).unwrap())
        .unwrap();
    let Msg::Heartbeat(Heartbeat {
        procedure_result,
        trajectory_done,
        ..
    }) = m
    else {
        panic!("{m:?}")
    };
    assert_eq!((procedure_result, trajectory_done), (3, true));
    let (_, m) = c
        .decode(&CanFrame::new(0x001, &[0, 0, 0, 0, 8, 0, 0xFE, 0]).unwrap())
        .unwrap();
    assert!(
        matches!(m, Msg::Heartbeat(h) if !h.trajectory_done),
        "{m:?}"
    );
    // Get_Error: u32 active_errors, u32 disarm_reason.
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&0x11u32.to_le_bytes());
    d[4..].copy_from_slice(&0x22u32.to_le_bytes());
    let (_, m) = c.decode(&CanFrame::new(0x003, &d).unwrap()).unwrap();
    assert_eq!(
        m,
        Msg::Error {
            active_errors: 0x11,
            disarm_reason: 0x22
        }
    );
    // Clear_Errors: u8 identify.
    let f = c.encode(node(0), &Msg::ClearErrors { identify: true });
    assert_eq!((f.id(), f.data()), (0x018, &[1u8][..]));
    // Heartbeat error bits (v0.6).
    assert_eq!(c.watchdog_expired_bit(), 0x0100_0000);
    assert_eq!(c.estop_requested_bit(), 0x0200_0000);
}

/// Not in the sheet: v0.5 `AxisError` bits as in odrive-cansimple 0.3.0 (a v0.5-era host
/// library): ERROR_WATCHDOG_TIMER_EXPIRED = 0x800, ERROR_ESTOP_REQUESTED = 0x4000. A second
/// source, not a firmware test.
#[test]
fn v05_error_bits_match_a_v05_era_library() {
    let c = Codec::new(ProtocolVersion::V0_5);
    assert_eq!(c.watchdog_expired_bit(), 0x800);
    assert_eq!(c.estop_requested_bit(), 0x4000);
    // And the v0.5 Clear_Errors has no payload (the codec's table; no second source here).
    let f = c.encode(node(0), &Msg::ClearErrors { identify: false });
    assert_eq!((f.id(), f.data().len()), (0x018, 0));
}
