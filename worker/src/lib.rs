//! commonfate robot worker: the simulated tabletop world (`sim`), later the daemon.

pub mod sim;
