//! End-to-end tests of the `mcrl` binary: logs written by independent tools (the Python `mcap`,
//! `mcap-ros1-support`, `mcap-ros2-support` and `rosbags` writers) and by `mcrl synth` are
//! ingested into a real store and checked against the contract (SPEC §2–5). One test binary,
//! so that the fixtures are written once and the binary is linked once.

mod bad_inputs;
mod cli;
mod cluster;
mod common;
mod containers;
#[cfg(feature = "torch")]
mod distributed;
mod dynamics;
mod golden;
mod independent_writers;
mod ingest_behaviour;
mod inspect;
mod object_store;
mod reference_protocol;
#[cfg(feature = "torch")]
mod segment;
mod serve_limits;
mod verify;
mod watch;
