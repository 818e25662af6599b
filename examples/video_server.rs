//! A reference external video generator: serves `g2a/<cluster>/generators/<name>` by the
//! contract of `protocol::msg::GenerateRequest` (see `docs/cluster.md`, "External video
//! generator"). This one serves the stand-in "model" (the first frame drifting sideways);
//! a real server replaces `drifting_first_frame` with a call into an image-to-video model,
//! such as a diffusers pipeline on a GPU host (`examples/diffusers_server.py` sketches that
//! in Python with the same contract).
//!
//! ```text
//! cargo run --release --example video_server -- tcp/127.0.0.1:7447 default standin
//! ```
//! then use `generator = "zenoh:standin"` in a `generate` stage.

use zenoh::Wait;

fn main() {
    let mut args = std::env::args().skip(1);
    let connect = args.next().unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let cluster = args.next().unwrap_or_else(|| "default".into());
    let name = args.next().unwrap_or_else(|| "standin".into());
    let mut config = zenoh::Config::default();
    let setup = config
        .insert_json5("mode", "\"client\"")
        .and_then(|()| config.insert_json5("connect/endpoints", &format!("[\"{connect}\"]")))
        .and_then(|()| config.insert_json5("scouting/multicast/enabled", "false"));
    if let Err(e) = setup {
        eprintln!("error: bad Zenoh configuration: {e}");
        std::process::exit(2);
    }
    let session = match zenoh::open(config).wait() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: cannot open a Zenoh session to {connect}: {e}");
            std::process::exit(1);
        }
    };
    println!("serving video generator `{name}` of cluster `{cluster}` via {connect}");
    if let Err(e) =
        datagen::generator::serve(&session, &cluster, &name, "standin@1", &datagen::generator::drifting_first_frame)
    {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
