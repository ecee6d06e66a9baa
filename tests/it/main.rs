//! The integration tests, as one test binary.
//!
//! Each file below was its own binary once. Every one of those linked the
//! whole crate and its dependencies again, so a clean `cargo test` wrote
//! gigabytes and spent most of its time linking; one binary links once.
//! Run one group with `cargo test --test it server::`, one test by its
//! full name, e.g. `cargo test --test it store::migrates`.

mod common;

mod anchoring;
mod auth;
mod cli;
mod compact;
mod concurrency;
mod conformance;
mod crash;
mod dashboard;
mod deploy;
mod disk;
mod formats;
// the GPU engine: built with `--features wgpu` (as CI builds the tests)
#[cfg(feature = "wgpu")]
mod gpu;
mod ground;
mod learned;
mod openapi;
mod place_recognition;
mod real_data;
mod recordings;
mod relocalize;
mod replicas;
mod rest_contract;
mod ring;
mod sensors;
mod server;
mod service;
mod simulator;
mod store;
mod tls;
mod uot;
