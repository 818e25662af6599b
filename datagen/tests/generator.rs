//! The external video generator contract over a real Zenoh session: a stand-in server that
//! honours it round-trips, and every way a server can break it is a clear error.

use std::sync::Arc;
use std::time::Duration;

use datagen::generator::{ZenohGenerator, drifting_first_frame, serve};
use protocol::msg::GenerateRequest;
use sim_workers::{Frame, GenerationRequest, VideoGenerator};
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

fn session(mode: &str, listen: &[String], connect: &[String]) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).expect("json");
    c.insert_json5("mode", &format!("\"{mode}\"")).expect("mode");
    c.insert_json5("listen/endpoints", &json(listen)).expect("listen");
    c.insert_json5("connect/endpoints", &json(connect)).expect("connect");
    c.insert_json5("scouting/multicast/enabled", "false").expect("scouting");
    zenoh::open(c).wait().expect("open")
}

type Gen = dyn Fn(&GenerateRequest, &Frame) -> Result<Vec<Frame>, String> + Send + Sync;

/// A router serving generator `name` with `f`, and a client session connected to it.
fn setup(name: &str, f: Arc<Gen>) -> (zenoh::Session, zenoh::Session) {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let server = session("router", std::slice::from_ref(&ep), &[]);
    let s2 = server.clone();
    let name = name.to_string();
    std::thread::spawn(move || serve(&s2, "gen-test", &name, "standin@1", &*f));
    let client = session("client", &[], &[ep]);
    std::thread::sleep(Duration::from_millis(300));
    (server, client)
}

fn request(frames: u32) -> GenerationRequest {
    let rgb: Vec<u8> = (0..32 * 24 * 3).map(|i| (i % 256) as u8).collect();
    GenerationRequest {
        first_frame: Frame { width: 32, height: 24, rgb },
        prompt: "A person opens the drawer, static camera".into(),
        seed: 7,
        frames,
        fps: 8.0,
        scene: None,
    }
}

#[test]
fn a_server_that_honours_the_contract_round_trips() {
    let (_s, client) = setup("ok", Arc::new(drifting_first_frame));
    let mut g = ZenohGenerator::new(client, "gen-test", "ok", Duration::from_secs(10));
    let v = g.generate(&request(12)).expect("generate");
    assert_eq!(v.frames.len(), 12);
    assert_eq!(v.generator, "standin@1");
    assert!(v.frames.iter().all(|f| (f.width, f.height) == (32, 24)));
    assert_eq!(v.frames[0], request(12).first_frame, "frame 0 is the first frame");
    assert_ne!(v.frames[11], v.frames[0], "the video moves");
    // Deterministic in the request: the same request gives the same video.
    assert_eq!(g.generate(&request(12)).expect("again").frames, v.frames);
}

#[test]
fn a_wrong_frame_count_is_an_error_that_names_the_generator() {
    let (_s, client) = setup(
        "short",
        Arc::new(|r: &GenerateRequest, f: &Frame| {
            let mut frames = drifting_first_frame(r, f)?;
            frames.pop();
            Ok(frames)
        }),
    );
    let mut g = ZenohGenerator::new(client, "gen-test", "short", Duration::from_secs(10));
    let e = g.generate(&request(8)).expect_err("short").to_string();
    assert!(e.contains("zenoh/short") && e.contains("7 frames, 8 were asked for"), "{e}");
}

#[test]
fn frames_of_another_size_are_refused() {
    let (_s, client) = setup(
        "resized",
        Arc::new(|r: &GenerateRequest, _f: &Frame| {
            Ok((0..r.frames).map(|_| Frame { width: 16, height: 16, rgb: vec![0; 16 * 16 * 3] }).collect())
        }),
    );
    let mut g = ZenohGenerator::new(client, "gen-test", "resized", Duration::from_secs(10));
    let e = g.generate(&request(4)).expect_err("size").to_string();
    assert!(e.contains("16x16") && e.contains("32x24"), "{e}");
}

#[test]
fn a_slow_or_absent_server_times_out() {
    let (_s, client) = setup(
        "slow",
        Arc::new(|r: &GenerateRequest, f: &Frame| {
            std::thread::sleep(Duration::from_secs(3));
            drifting_first_frame(r, f)
        }),
    );
    let mut g = ZenohGenerator::new(client.clone(), "gen-test", "slow", Duration::from_millis(800));
    let e = g.generate(&request(4)).expect_err("slow").to_string();
    assert!(e.contains("no answer within"), "{e}");
    let mut absent = ZenohGenerator::new(client, "gen-test", "nobody", Duration::from_millis(500));
    let e = absent.generate(&request(4)).expect_err("absent").to_string();
    assert!(e.contains("is the generator server running"), "{e}");
}

#[test]
fn a_refusal_carries_the_servers_reason() {
    let (_s, client) =
        setup("picky", Arc::new(|_: &GenerateRequest, _: &Frame| Err("prompt not supported by this model".into())));
    let mut g = ZenohGenerator::new(client, "gen-test", "picky", Duration::from_secs(10));
    let e = g.generate(&request(4)).expect_err("refused").to_string();
    assert!(e.contains("prompt not supported by this model"), "{e}");
}
