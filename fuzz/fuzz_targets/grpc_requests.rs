//! Any bytes, as the protobuf body of a gRPC request that carries a scan
//! (the first byte picks which), decoded by prost and then checked as the
//! handlers check it (and its scan read as the service reads it): an
//! error or a request, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use placemap::io::read_cloud_bytes;
use placemap::server::grpc::{keyframe_upload, pb, query_request, relocalize_request};
use prost::Message;

/// The fuzzers' point limit (the server's default is 2 M).
const MAX_POINTS: usize = 1 << 22;

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    match which % 4 {
        0 => {
            if let Ok(r) = pb::RelocalizeRequest::decode(body)
                && let Ok(req) = relocalize_request(r)
                && let Ok(cloud) = read_cloud_bytes(req.cloud.format, &req.cloud.bytes, MAX_POINTS)
            {
                assert!(!cloud.is_empty() && cloud.len() <= MAX_POINTS);
                if let Some(p) = req.prior {
                    assert!(p.radius.is_none_or(|r| r != 0.0));
                }
            }
        }
        1 => {
            if let Ok(r) = pb::QueryRequest::decode(body)
                && let Ok((_, scan, _, _)) = query_request(r)
            {
                let _ = read_cloud_bytes(scan.format, &scan.bytes, MAX_POINTS);
            }
        }
        2 => {
            if let Ok(r) = pb::UploadSessionRequest::decode(body)
                && let Some(pb::upload_session_request::Item::Keyframe(kf)) = r.item
            {
                let _ = keyframe_upload(kf, 0);
            }
        }
        _ => {
            // the small requests: decoding alone must hold
            let _ = pb::CreateMapRequest::decode(body);
            let _ = pb::ListSessionsRequest::decode(body);
            let _ = pb::GetKeyframeRequest::decode(body);
        }
    }
});
