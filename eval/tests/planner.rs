//! The chat planner against a local stand-in for an OpenAI-compatible endpoint (plain HTTP
//! on a free loopback port), and against one that is down.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use eval::planner::{ActivityRequest, ChatPlanner, InlineActivity, Plan, Planner};
use protocol::{Classified, FailureKind};
use sim_workers::{Level, Suite};

/// What the stand-in saw of one request.
#[derive(Debug, Clone, Default)]
struct Seen {
    path: String,
    authorization: Option<String>,
    body: String,
}

/// Serves `answers` (chat-completion message contents) in turn, one per connection.
fn stand_in(answers: Vec<String>) -> (String, Arc<Mutex<Vec<Seen>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let url = format!("http://{}/v1", listener.local_addr().expect("addr"));
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    std::thread::spawn(move || {
        for (stream, content) in listener.incoming().zip(answers) {
            let Ok(mut stream) = stream else { return };
            let mut reader = BufReader::new(stream.try_clone().expect("clone"));
            let mut line = String::new();
            reader.read_line(&mut line).expect("request line");
            let path = line.split_whitespace().nth(1).unwrap_or_default().to_string();
            let (mut length, mut authorization) = (0usize, None);
            loop {
                let mut h = String::new();
                reader.read_line(&mut h).expect("header");
                let h = h.trim_end();
                if h.is_empty() {
                    break;
                }
                let (k, v) = h.split_once(':').unwrap_or((h, ""));
                match k.to_ascii_lowercase().as_str() {
                    "content-length" => length = v.trim().parse().unwrap_or(0),
                    "authorization" => authorization = Some(v.trim().to_string()),
                    _ => {}
                }
            }
            let mut body = vec![0; length];
            reader.read_exact(&mut body).expect("body");
            log.lock().expect("log").push(Seen { path, authorization, body: String::from_utf8_lossy(&body).into() });
            let answer = serde_json::json!({
                "id": "chatcmpl-1",
                "object": "chat.completion",
                "choices": [{ "index": 0, "message": { "role": "assistant", "content": content }, "finish_reason": "stop" }],
            })
            .to_string();
            let _ = write!(
                stream,
                "HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{answer}",
                answer.len()
            );
        }
    });
    (url, seen)
}

fn chat(url: &str, key_env: Option<&str>) -> Planner {
    Planner::Chat(ChatPlanner {
        url: url.to_string(),
        model: "stand-in".into(),
        api_key_env: key_env.map(str::to_string),
        timeout_secs: 5,
    })
}

fn activity(description: &str) -> ActivityRequest {
    ActivityRequest::Inline(InlineActivity {
        name: "stow".into(),
        description: description.into(),
        level: Level::MG,
        steps: None,
    })
}

#[test]
fn the_chat_planner_plans_from_a_compatible_endpoint_and_its_answer_is_checked() {
    let suite = Suite::builtin().expect("suite");
    let (url, seen) = stand_in(vec![
        "Here is the plan:\n```json\n[\"open_drawer\", \"block_on_mat\", \"close_drawer\"]\n```".into(),
        "[\"open_drawer\", \"fly_away\"]".into(),
        "I cannot help with that.".into(),
    ]);
    // The API key comes from a variable of the worker's environment, never from the file.
    let key_var = "G2A_TEST_PLANNER_KEY_UNSET";
    let planner = chat(&url, None);
    let plan = planner.plan(&suite, &activity("put the block away and close the drawer")).expect("plan");
    assert_eq!(plan.steps, ["open_drawer", "block_on_mat", "close_drawer"]);
    assert_eq!(plan.level, Level::MG);
    let first = seen.lock().expect("seen")[0].clone();
    assert_eq!(first.path, "/v1/chat/completions");
    assert!(first.authorization.is_none(), "no key configured, no authorization header");
    let body: serde_json::Value = serde_json::from_str(&first.body).expect("a JSON request");
    assert_eq!(body["model"], "stand-in");
    assert_eq!(body["temperature"], 0.0);
    let prompt = body["messages"][1]["content"].as_str().expect("user message");
    assert!(prompt.contains("put the block away") && prompt.contains("- open_drawer: open the drawer"), "{prompt}");
    assert!(!prompt.contains("open_door"), "only the level's tasks are offered: {prompt}");

    // Each failure has the kind the scheduler retries on: a plan that does not fit the suite
    // is bad input, an answer that is not a plan is the endpoint's, a missing key the worker's.
    let err = planner.plan(&suite, &activity("something else")).expect_err("an unknown skill");
    assert_eq!(err.kind(), FailureKind::BadInput, "{err}");
    assert!(err.to_string().contains("step `fly_away`"), "{err}");
    let err = planner.plan(&suite, &activity("something else")).expect_err("no array");
    assert_eq!(err.kind(), FailureKind::Transport, "{err}");
    assert!(err.to_string().contains("not a JSON array"), "{err}");

    let err = chat(&url, Some(key_var)).plan(&suite, &activity("x")).expect_err("the key variable is unset");
    assert_eq!(err.kind(), FailureKind::Worker, "{err}");
    let err = err.to_string();
    assert!(err.contains(key_var) && err.contains("not set"), "{err}");
}

#[test]
fn a_planner_endpoint_that_is_down_is_a_clear_error() {
    let suite = Suite::builtin().expect("suite");
    // A port that nothing listens on: bind, read the port, close.
    let port = TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port();
    let started = std::time::Instant::now();
    let err = chat(&format!("http://127.0.0.1:{port}/v1"), None)
        .plan(&suite, &activity("open the drawer"))
        .expect_err("nothing listens");
    assert!(started.elapsed() < Duration::from_secs(5));
    assert_eq!(err.kind(), FailureKind::Transport, "{err}");
    let err = err.to_string();
    assert!(err.contains("did not answer") && err.contains("planner = \"builtin\""), "{err}");
}
