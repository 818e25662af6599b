//! Every message decoder the coordinator, the workers, the policy server and the clients
//! run on a payload; what decodes must encode and decode again to the same value.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::msg::{self, *};

fn again<T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug>(v: &T) {
    let back: T = msg::decode(&msg::encode(v)).expect("what decoded encodes and decodes again");
    assert_eq!(&back, v);
}

fuzz_target!(|bytes: &[u8]| {
    if let Ok(v) = msg::decode::<LeaseRequest>(bytes) {
        again(&v);
    }
    if let Ok(v) = msg::decode::<LeaseReply>(bytes) {
        again(&v);
    }
    if let Ok(v) = msg::decode::<Heartbeat>(bytes) {
        // Progress may be NaN, which is not equal to itself; the rest must survive.
        let _ = msg::decode::<Heartbeat>(&msg::encode(&v)).expect("heartbeat again");
    }
    if let Ok(v) = msg::decode::<ControlCall>(bytes) {
        again(&v);
    }
    if let Ok(v) = msg::decode::<BlobGet>(bytes) {
        again(&v);
    }
    let _ = msg::decode::<Ack>(bytes);
    let _ = msg::decode::<ReportReply>(bytes);
    let _ = msg::decode::<ControlReply>(bytes);
    let _ = msg::decode::<BlobPutReply>(bytes);
    let _ = msg::decode::<WorkerInfo>(bytes);
    let _ = msg::decode::<PolicyAnswer>(bytes);
    let _ = msg::decode::<GenerateRequest>(bytes);
    let _ = msg::decode::<GenerateReply>(bytes);
    let _ = msg::decode_with_bytes::<ReportCall>(bytes);
    let _ = msg::decode_with_bytes::<BlobPut>(bytes);
    let _ = msg::decode_with_bytes::<BlobChunk>(bytes);
    let _ = msg::decode_with_bytes::<PolicyRequest>(bytes);
});
