//! placemap: LiDAR place recognition and relocalization as a service.
//!
//! The pipeline, in the order a query flows through it:
//!
//! 1. [`cloud`], [`io`], [`voxel`]: a scan arrives as a point cloud;
//! 2. [`ground`]: every point gets its ground probability P_G;
//! 3. [`descriptor`]: a global descriptor of the scan, RING (invariant to
//!    yaw and translation, and giving both back) or Scan Context;
//! 4. [`index`]: the map's keyframes nearest to it, re-ranked, each with a
//!    coarse 3-DoF pose that seeds step 7;
//! 5. [`features`]: keypoints with local features F;
//! 6. [`uot`]: the unbalanced transport plan between query and candidates;
//! 7. [`relocalize`]: NFC weights, weighted Kabsch ([`registration`]), ICP,
//!    confidence.
//!
//! [`learned`] replaces steps 3 and 5 with an encoder and a NetVLAD head
//! trained with the NFC losses (`placemap train`).
//!
//! [`eval`] runs the paper's protocols over whole sequences.
//!
//! Around it: [`pose`] and [`dataset`] for trajectories and KITTI-layout
//! data, [`recording`] for ROS 2 bags as mapping sessions, [`sim`] for
//! the LiDAR simulator that gives us loops and reverse revisits along real
//! trajectories, [`stats`] and [`render`] for looking at scans, and [`cli`]
//! for the `placemap` command.

pub mod anchor;
pub mod bench;
pub mod cli;
pub mod client;
pub mod cloud;
pub mod crypto;
pub mod dataset;
pub mod descriptor;
pub mod digest;
pub mod error;
pub mod eval;
pub mod features;
pub mod ground;
pub mod index;
pub mod io;
pub mod learned;
pub mod math;
pub mod pose;
pub mod recording;
pub mod registration;
pub mod relocalize;
pub mod render;
pub mod report;
pub mod rng;
pub mod sensor;
pub mod server;
pub mod service;
pub mod sim;
pub mod stats;
pub mod store;
pub mod uot;
pub mod voxel;

pub use cloud::PointCloud;
pub use error::{Error, Result};
pub use pose::{Pose, Trajectory};
