//! Any bytes, as the protobuf body of a gRPC request that carries a scan
//! (the first byte picks which), decoded by prost and then checked as the
//! handlers check it: an error or a request, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use placemap::server::grpc::{keyframe_upload, pb, query_request, relocalize_request};
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    match which % 4 {
        0 => {
            if let Ok(r) = pb::RelocalizeRequest::decode(body)
                && let Ok(req) = relocalize_request(r)
            {
                assert!(!req.cloud.is_empty());
                if let Some(p) = req.prior {
                    assert!(p.radius.is_finite() && p.radius > 0.0);
                }
            }
        }
        1 => {
            if let Ok(r) = pb::QueryRequest::decode(body) {
                let _ = query_request(&r);
            }
        }
        2 => {
            if let Ok(r) = pb::UploadSessionRequest::decode(body)
                && let Some(pb::upload_session_request::Item::Keyframe(kf)) = r.item
            {
                let _ = keyframe_upload(&kf, 0);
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
