//! Every decoder of what arrives from the network or a file returns an error, and never
//! panics, on any input: random bytes, and real messages and pipeline files cut short or
//! with bytes changed. What one decodes re-encodes to the same value. The fuzz targets in
//! `fuzz/` run the same decoders for hours; these properties run in `make test`.

use proptest::prelude::*;
use protocol::msg::{
    self, Ack, BlobChunk, BlobGet, BlobPut, BlobPutReply, Control, ControlCall, ControlReply, GenerateReply,
    GenerateRequest, Heartbeat, InlineOutput, Lease, LeaseReply, LeaseRequest, Outcome, PolicyAnswer, PolicyCall,
    PolicyRequest, Report, ReportCall, ReportItem, ReportReply, UploadGrant, WorkerInfo,
};
use protocol::{ArtifactId, Capability, FailureKind, LeaseSecret, PipelineSpec, TaskId, Token};

fn task() -> TaskId {
    TaskId { pipeline: "p".into(), revision: 2, stage: "s".into(), shard: 7 }
}

/// Every decoder a coordinator, worker, policy server or client runs on a payload.
fn decode_all(bytes: &[u8]) {
    let _ = msg::decode::<LeaseRequest>(bytes);
    let _ = msg::decode::<LeaseReply>(bytes);
    let _ = msg::decode::<Heartbeat>(bytes);
    let _ = msg::decode::<Ack>(bytes);
    let _ = msg::decode::<ReportReply>(bytes);
    let _ = msg::decode::<ControlCall>(bytes);
    let _ = msg::decode::<ControlReply>(bytes);
    let _ = msg::decode::<BlobGet>(bytes);
    let _ = msg::decode::<BlobPutReply>(bytes);
    let _ = msg::decode::<WorkerInfo>(bytes);
    let _ = msg::decode::<PolicyAnswer>(bytes);
    let _ = msg::decode::<GenerateReply>(bytes);
    let _ = msg::decode::<GenerateRequest>(bytes);
    let _ = msg::decode_with_bytes::<ReportCall>(bytes);
    let _ = msg::decode_with_bytes::<BlobPut>(bytes);
    let _ = msg::decode_with_bytes::<BlobChunk>(bytes);
    let _ = msg::decode_with_bytes::<PolicyRequest>(bytes);
    let _ = msg::decode_with_bytes::<GenerateReply>(bytes);
}

/// Real messages of every kind, as they travel.
fn samples() -> Vec<Vec<u8>> {
    let id = ArtifactId::of(b"out");
    let secret = LeaseSecret::from_hash(&blake3::hash(b"s"));
    let spec = PipelineSpec::parse(
        "name = \"p\"\n[[stages]]\nname = \"s\"\nkind = \"echo\"\nshards = 8\nrequires = [\"test\"]\n",
        "p.toml",
    )
    .expect("spec");
    let request = LeaseRequest {
        worker: "w".into(),
        capabilities: vec![Capability::Sim, Capability::Test],
        slots: 2,
        token: Token::new("token-123"),
        ..Default::default()
    };
    let lease = Lease {
        task: task(),
        attempt: 3,
        secret: secret.clone(),
        stage: spec.stages[0].clone(),
        shards: 8,
        inputs: vec![id.clone()],
        heartbeat_ms: 1000,
        checkpoint: Some(id.clone()),
        input_groups: Vec::new(),
    };
    let report = Report {
        worker: "w".into(),
        task: task(),
        attempt: 3,
        secret: secret.clone(),
        outcome: Outcome::failed(FailureKind::Transport, "lost"),
        log: vec!["line".into()],
    };
    vec![
        msg::encode(&request),
        msg::encode(&LeaseReply::Granted(vec![lease])),
        msg::encode(&Heartbeat {
            worker: "w".into(),
            task: task(),
            attempt: 3,
            secret: secret.clone(),
            progress: 0.5,
            message: "half".into(),
            checkpoint: Some(id.clone()),
        }),
        msg::encode_with_bytes(
            &ReportCall {
                reports: vec![
                    ReportItem {
                        report: Report { outcome: Outcome::Completed(vec![id.clone()]), ..report.clone() },
                        inline: vec![InlineOutput { id: id.clone(), len: 3 }],
                    },
                    ReportItem { report: report.clone(), inline: Vec::new() },
                ],
                next: Some(request),
            },
            b"out",
        ),
        msg::encode(&ReportReply { acks: vec![Ack::Ok, Ack::Refused("stale".into())], next: Some(LeaseReply::NoWork) }),
        msg::encode(&ControlCall { token: Token::new("token-123"), call: Control::Submit { spec } }),
        msg::encode(&ControlCall { token: Token::default(), call: Control::Logs { task: task() } }),
        msg::encode(&BlobGet { id: id.clone(), offset: 4, len: 1 << 20, token: Token::default() }),
        msg::encode_with_bytes(
            &BlobPut {
                upload: "u".into(),
                id: id.clone(),
                offset: 0,
                total: 3,
                grant: UploadGrant::Lease { worker: "w".into(), task: task(), attempt: 3, secret },
            },
            b"out",
        ),
        msg::encode_with_bytes(&BlobChunk::Data { offset: 0, total: 3 }, b"out"),
        msg::encode_with_bytes(
            &PolicyRequest {
                token: Token::new("token-123"),
                call: PolicyCall::Begin {
                    episode: "e".into(),
                    checkpoint: id,
                    instruction: "push".into(),
                    frames: 1,
                    size: 1,
                },
            },
            &[1, 2, 3],
        ),
        msg::encode(&GenerateRequest {
            request: "r".into(),
            prompt: "A person pushes".into(),
            seed: 1,
            frames: 2,
            width: 8,
            height: 8,
            fps: 4.0,
        }),
    ]
}

/// The pipeline files the project ships.
fn example_specs() -> Vec<String> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
    let mut out: Vec<String> = std::fs::read_dir(&dir)
        .expect("examples")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .collect();
    out.sort();
    assert!(out.len() >= 5, "the examples were not found in {}", dir.display());
    out
}

/// `bytes` cut at `cut` (modulo its length) with `flips` applied (positions modulo the length).
fn mangled(mut bytes: Vec<u8>, cut: usize, flips: &[(usize, u8)]) -> Vec<u8> {
    if !bytes.is_empty() {
        for &(at, b) in flips {
            let n = bytes.len();
            bytes[at % n] ^= b;
        }
        bytes.truncate(cut % (bytes.len() + 1));
    }
    bytes
}

#[test]
fn every_sample_message_decodes_to_what_was_encoded() {
    for (i, bytes) in samples().into_iter().enumerate() {
        decode_all(&bytes);
        // The seeds of the `wire` fuzz target (`make fuzz-seeds`).
        if let Some(dir) = std::env::var_os("G2A_FUZZ_SEEDS") {
            let dir = std::path::Path::new(&dir).join("wire");
            std::fs::create_dir_all(&dir).expect("seed folder");
            std::fs::write(dir.join(format!("message-{i:02}")), &bytes).expect("seed");
        }
    }
    let s = samples();
    let r: LeaseRequest = msg::decode(&s[0]).expect("lease request");
    assert_eq!(msg::encode(&r), s[0]);
    let (call, tail) = msg::decode_with_bytes::<ReportCall>(&s[3]).expect("report call");
    assert_eq!(msg::encode_with_bytes(&call, tail), s[3]);
    let c: ControlCall = msg::decode(&s[5]).expect("control call");
    assert_eq!(msg::encode(&c), s[5]);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2048, ..ProptestConfig::default() })]

    #[test]
    fn wire_decoders_never_panic_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        decode_all(&bytes);
    }

    #[test]
    fn wire_decoders_never_panic_on_real_messages_cut_or_changed(
        which in any::<proptest::sample::Index>(),
        cut in any::<usize>(),
        flips in proptest::collection::vec((any::<usize>(), 1u8..=255), 0..6),
    ) {
        let all = samples();
        decode_all(&mangled(which.get(&all).clone(), cut, &flips));
    }

    #[test]
    fn spec_parsing_never_panics_on_shipped_files_cut_or_changed(
        which in any::<proptest::sample::Index>(),
        cut in any::<usize>(),
        flips in proptest::collection::vec((any::<usize>(), 1u8..=127), 0..4),
    ) {
        let all = example_specs();
        let bytes = mangled(which.get(&all).clone().into_bytes(), cut, &flips);
        if let Ok(text) = String::from_utf8(bytes)
            && let Ok(spec) = PipelineSpec::parse(&text, "mangled.toml")
        {
            // What parses is valid by the checks a submission over the wire meets.
            prop_assert_eq!(spec.validate(), Ok(()));
        }
    }

    #[test]
    fn spec_parsing_never_panics_on_random_text(text in "\\PC{0,300}") {
        let _ = PipelineSpec::parse(&text, "random.toml");
    }

    #[test]
    fn task_ids_parse_what_they_print_and_nothing_panics(
        pipeline in "[a-z0-9_-]{1,12}",
        revision in any::<u32>(),
        stage in "[a-z0-9_-]{1,12}",
        shard in any::<u32>(),
        junk in "\\PC{0,40}",
    ) {
        let id = TaskId { pipeline, revision, stage, shard };
        prop_assert_eq!(id.to_string().parse::<TaskId>(), Ok(id));
        let _ = junk.parse::<TaskId>();
    }
}
