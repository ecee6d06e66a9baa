//! Evaluation: the paper's protocols, on any KITTI-layout sequence.
//!
//! - [`metrics`]: precision–recall, AP (both protocols), F1;
//! - [`place_recognition`]: the retrieval pipeline under LCDNet's protocols;
//! - [`registration`]: LCDNet's registration protocol;
//! - [`cross_session`]: the server's own path, one session's scans
//!   relocalized in a map made of another.

pub mod anchoring;
pub mod cross_session;
pub mod metrics;
pub mod place_recognition;
pub mod registration;
