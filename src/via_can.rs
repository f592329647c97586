//! `--backend sim --via-can`: the simulator's wheels behind simulated ODrive nodes on the
//! in-process CAN bus, so the real protocol code (`drivers::odrive::OdriveBase`) drives the
//! simulated robot. The loop talks to [`ViaCanBase`] exactly as it talks to a robot's base.

use drivers::odrive::{OdriveConfig, SimCanDrive};
use runtime::hal::{DriveBase, HalError};
use runtime::msg::{Action, BaseStatus, Instant, MotionReport};
use sim_backend::SimBackend;

/// A drive base whose motions go over CAN to simulated ODrives; the body motion their
/// wheels produce moves the simulated robot (with the simulator's actuation noise on top).
pub struct ViaCanBase {
    sim: SimBackend,
    pub drive: SimCanDrive,
    action: Option<Action>,
}

impl ViaCanBase {
    /// Builds the bus and the two simulated nodes and runs the drive start-up sequence
    /// (Clear_Errors, closed loop, velocity mode) over the bus at `now`.
    pub fn start(sim: SimBackend, cfg: OdriveConfig, now: Instant) -> anyhow::Result<Self> {
        let mut drive = SimCanDrive::new(cfg)?;
        drive
            .start_and_wait(now)
            .map_err(|e| anyhow::anyhow!("simulated ODrive start-up over CAN failed: {e}"))?;
        Ok(ViaCanBase {
            sim,
            drive,
            action: None,
        })
    }

    /// Points the base at another simulator (a new scene) without restarting the drives.
    pub fn set_sim(&mut self, sim: SimBackend) {
        self.sim = sim;
    }
}

impl DriveBase for ViaCanBase {
    fn execute(&mut self, action: Action) -> Result<(), HalError> {
        self.drive.take_body_motion();
        self.drive.execute(action)?;
        self.action = Some(action);
        Ok(())
    }

    fn poll_motion(&mut self, now: Instant) -> Result<Option<MotionReport>, HalError> {
        match self.drive.poll_motion(now)? {
            None => Ok(None),
            Some(_wheels) => {
                let moved = self.drive.take_body_motion();
                let action = self
                    .action
                    .take()
                    .ok_or(HalError::Protocol("motion finished without a command"))?;
                Ok(Some(self.sim.step_measured(
                    action,
                    moved.dx_m,
                    moved.dyaw_rad,
                )))
            }
        }
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.action = None;
        self.drive.stop()
    }

    fn status(&mut self) -> BaseStatus {
        self.drive.status()
    }

    fn motion_timeout(&self) -> core::time::Duration {
        self.drive.motion_timeout()
    }
}
