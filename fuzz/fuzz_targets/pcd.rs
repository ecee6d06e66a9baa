//! Any bytes, as a pcd request body: an error or a cloud, never a panic.
//! A cloud that comes back has passed the readers' own checks.
#![no_main]

use libfuzzer_sys::fuzz_target;
use placemap::io::{Format, read_cloud_bytes};

fuzz_target!(|data: &[u8]| {
    if let Ok(cloud) = read_cloud_bytes(Format::Pcd, data, 1 << 22) {
        assert!(!cloud.is_empty());
        assert!(cloud.validate().is_ok());
    }
});
