//! Evaluation: the paper's protocols, on any KITTI-layout sequence.
//!
//! - [`metrics`]: precision–recall, AP (both protocols), F1;
//! - [`place_recognition`]: the retrieval pipeline under LCDNet's protocols.

pub mod metrics;
pub mod place_recognition;
pub mod registration;
