//! The in-process harness: a server on a task of this process
//! ([`commonfate_server::startup::InProcessServer`]) and sim robots that talk to it over
//! loopback HTTP with the worker's own daemon, client and spool — the same code a robot PC
//! runs (the demo, the experiments) — and, in [`collect`], the fast collection path that runs
//! the same robot, policy, segmentation and labeler in process without HTTP (`bench
//! curve`).

pub mod collect;
pub mod pool_file;
pub mod sample;

use std::path::PathBuf;
use std::time::Duration;

use commonfate_proto::wire::SegmentQuery;
use commonfate_sim::WorldConfig;
use commonfate_worker::cli_work::GraspKind;
use commonfate_worker::client::{Client, ClientConfig};
use commonfate_worker::daemon::{Daemon, DaemonConfig};
use commonfate_worker::grasp::{GraspMode, Gripper};
use commonfate_worker::policy::PolicyConfig;
use commonfate_worker::robot::SimRobot;
use commonfate_worker::spool::Spool;

/// One simulated robot of a harness run.
#[derive(Debug, Clone)]
pub struct SimWorker {
    /// Robot id (`sim-K`).
    pub id: String,
    /// Seed of its world and policy.
    pub seed: u64,
    /// Its world.
    pub world: WorldConfig,
    /// What it asks `POST /segment` for.
    pub segment: SegmentQuery,
    /// Its spool directory.
    pub spool: PathBuf,
    /// Interactions before it stops (`Some(0)`: wait for quotas).
    pub interactions: Option<u64>,
    /// Where its jaws go on a chosen hypothesis.
    pub grasp: GraspMode,
}

impl SimWorker {
    /// Robot `k` of a run seeded `seed`: id `sim-K`, seed `seed × 1000 + k`, 4 cameras.
    pub fn numbered(k: usize, seed: u64, spool: PathBuf) -> SimWorker {
        SimWorker {
            id: format!("sim-{k}"),
            seed: seed * 1000 + k as u64,
            world: WorldConfig::default(),
            segment: SegmentQuery::default(),
            spool,
            interactions: None,
            grasp: GraspMode::Centroid,
        }
    }

    /// Its daemon against the server at `url`, past the start-up check.
    pub fn daemon(self, url: &str) -> anyhow::Result<Daemon<SimRobot>> {
        let robot = SimRobot::new(self.id, self.world, self.seed, 4)?;
        let mut cc = ClientConfig::new(url.to_string(), None);
        cc.segment = self.segment;
        let spool = Spool::open(&self.spool)?;
        let config = DaemonConfig {
            interactions: self.interactions,
            seed: self.seed,
            policy: PolicyConfig {
                grasp: self.grasp,
                ..PolicyConfig::default()
            },
            ..DaemonConfig::default()
        };
        let mut d = Daemon::new(robot, Client::new(cc), spool, config)?;
        d.preflight(Duration::from_secs(30))?;
        Ok(d)
    }
}

/// The grasp a `--grasp` choice names for robots in `world`: the planned grasp with the
/// sim gripper's own opening and jaw sizes.
pub fn grasp_mode(kind: GraspKind, world: &WorldConfig) -> GraspMode {
    match kind {
        GraspKind::Centroid => GraspMode::Centroid,
        GraspKind::Planned => GraspMode::Planned(Gripper {
            opening: world.physics.gripper_opening,
            finger_width: world.physics.finger_width,
            jaw_thickness: world.physics.jaw_thickness,
            ..Gripper::default()
        }),
    }
}

/// Runs `d` until its quota is done and uploaded (the harness's poll and backoff settings).
pub fn run_to_quota(d: &mut Daemon<SimRobot>) -> anyhow::Result<()> {
    d.run(
        Duration::from_millis(200),
        Duration::from_secs(10),
        |_, _| {},
    )?;
    Ok(())
}

/// Robot `k`'s share of `total` interactions over `n` robots (the first `total % n` do one
/// more).
pub fn share(total: u64, k: usize, n: usize) -> u64 {
    let n = n.max(1) as u64;
    total / n + u64::from((k as u64) < total % n)
}

#[cfg(test)]
mod tests {
    #[test]
    fn shares_add_up() {
        for (total, n) in [(0, 2), (7, 2), (2400, 2), (5, 3), (1, 4)] {
            let parts: Vec<u64> = (0..n).map(|k| super::share(total, k, n)).collect();
            assert_eq!(parts.iter().sum::<u64>(), total, "{parts:?}");
            assert!(parts.iter().max().unwrap() - parts.iter().min().unwrap() <= 1);
        }
    }
}
