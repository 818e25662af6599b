//! The planner of long-horizon chains: which of the suite's tasks, in which order, make up
//! an activity.
//!
//! Two planners: the built-in table (`[activities]` of the task suite: description, level,
//! steps), and an OpenAI-compatible chat endpoint (`planner = { url = "...", model = "..." }`,
//! off by default) that is given the activity's description and the tasks of its level and
//! answers with a JSON array of task names. Either way the plan is checked against the suite
//! (every step a task of the level) before anything runs, and recorded in the output.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use sim_workers::{Level, Split, Suite};

pub use protocol::records::PlannedActivity;

pub use protocol::stage::{ActivityRequest, ChatPlanner, InlineActivity, Planner};

/// Why an activity could not be planned.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    /// The request or its plan does not fit the suite: an unknown activity, no steps, a
    /// step that is not a task of the activity's level.
    #[error("{0}")]
    Invalid(String),
    /// The chat endpoint did not answer, or answered with something that is not a plan.
    #[error("{0}")]
    Endpoint(String),
    /// This worker lacks what the planner needs (its API key variable).
    #[error("{0}")]
    Worker(String),
}

impl protocol::Classified for PlanError {
    fn kind(&self) -> protocol::FailureKind {
        match self {
            PlanError::Invalid(_) => protocol::FailureKind::BadInput,
            PlanError::Endpoint(_) => protocol::FailureKind::Transport,
            PlanError::Worker(_) => protocol::FailureKind::Worker,
        }
    }
}

/// Planning with a chain stage's planner.
pub trait Plan {
    /// What the report says the plans came from.
    fn describe(&self) -> String;
    /// Plans every activity of `requests` and checks each plan against the suite.
    fn plan_all(&self, suite: &Suite, requests: &[ActivityRequest]) -> Result<Vec<PlannedActivity>, PlanError>;
    /// Plans one activity.
    fn plan(&self, suite: &Suite, request: &ActivityRequest) -> Result<PlannedActivity, PlanError>;
}

impl Plan for Planner {
    fn describe(&self) -> String {
        match self {
            Planner::Builtin => "builtin".into(),
            Planner::Chat(c) => format!("chat:{}@{}", c.model, c.url),
        }
    }

    fn plan_all(&self, suite: &Suite, requests: &[ActivityRequest]) -> Result<Vec<PlannedActivity>, PlanError> {
        requests.iter().map(|r| self.plan(suite, r)).collect()
    }

    fn plan(&self, suite: &Suite, request: &ActivityRequest) -> Result<PlannedActivity, PlanError> {
        let (name, description, level, steps) = resolve(suite, request)?;
        let steps = match (self, steps) {
            (Planner::Builtin, Some(steps)) => steps,
            (Planner::Builtin, None) => {
                return Err(PlanError::Invalid(format!(
                    "activity `{name}` gives no `steps`, and the built-in planner only knows the suite's table ({}); give its steps or a chat planner",
                    known(suite)
                )));
            }
            (Planner::Chat(chat), _) => chat_plan(chat, suite, &name, &description, level)?,
        };
        let plan = PlannedActivity { name, description, level, steps };
        check_plan(suite, &plan)?;
        Ok(plan)
    }
}

fn known(suite: &Suite) -> String {
    suite.activities.keys().cloned().collect::<Vec<_>>().join(", ")
}

/// Name, description, level and (if known) steps of a request.
type Resolved = (String, String, Level, Option<Vec<String>>);

fn resolve(suite: &Suite, request: &ActivityRequest) -> Result<Resolved, PlanError> {
    match request {
        ActivityRequest::Named(name) => {
            let a = suite.activities.get(name).ok_or_else(|| {
                PlanError::Invalid(format!(
                    "activity `{name}` is not in suite `{}`'s table; the activities are {}",
                    suite.name,
                    known(suite)
                ))
            })?;
            Ok((name.clone(), a.description.clone(), a.level, Some(a.steps.clone())))
        }
        ActivityRequest::Inline(a) => Ok((a.name.clone(), a.description.clone(), a.level, a.steps.clone())),
    }
}

/// Every step a task of the activity's level, at least one step, at most 12.
pub fn check_plan(suite: &Suite, plan: &PlannedActivity) -> Result<(), PlanError> {
    if plan.steps.is_empty() || plan.steps.len() > 12 {
        return Err(PlanError::Invalid(format!(
            "activity `{}` has {} steps; a chain has 1 to 12",
            plan.name,
            plan.steps.len()
        )));
    }
    for step in &plan.steps {
        suite
            .check_membership(step, Split::Eval(plan.level))
            .map_err(|e| PlanError::Invalid(format!("activity `{}`: step `{step}`: {e}", plan.name)))?;
    }
    Ok(())
}

#[derive(Serialize)]
struct ChatMessage<'a> {
    role: &'a str,
    content: String,
}

#[derive(Serialize)]
struct ChatRequest<'a> {
    model: &'a str,
    temperature: f64,
    messages: Vec<ChatMessage<'a>>,
}

#[derive(Deserialize)]
struct ChatResponse {
    choices: Vec<ChatChoice>,
}

#[derive(Deserialize)]
struct ChatChoice {
    message: ChatAnswer,
}

#[derive(Deserialize)]
struct ChatAnswer {
    content: String,
}

/// The question a chat planner's model gets: the level's tasks as skills, the activity, and
/// the answer's form.
pub fn chat_prompt(suite: &Suite, description: &str, level: Level) -> String {
    let mut skills = String::new();
    for name in &suite.draw(Split::Eval(level)).tasks {
        if let Some(t) = suite.task(name) {
            skills.push_str(&format!("- {}: {}\n", t.name, t.instruction.replace("{object}", &t.object)));
        }
    }
    format!(
        "A robot can do these skills, one at a time, on one table:\n{skills}\nActivity: {description}\n\nAnswer with a JSON array of skill names, in the order the robot should do them, and nothing else."
    )
}

/// The steps a chat planner's model answers for an activity.
fn chat_plan(
    chat: &ChatPlanner,
    suite: &Suite,
    name: &str,
    description: &str,
    level: Level,
) -> Result<Vec<String>, PlanError> {
    let url = format!("{}/chat/completions", chat.url.trim_end_matches('/'));
    let body = ChatRequest {
        model: &chat.model,
        temperature: 0.0,
        messages: vec![
            ChatMessage {
                role: "system",
                content: "You plan robot activities as sequences of the skills you are given.".into(),
            },
            ChatMessage { role: "user", content: chat_prompt(suite, description, level) },
        ],
    };
    let body = serde_json::to_string(&body).map_err(|e| PlanError::Endpoint(format!("encoding the request: {e}")))?;
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(chat.timeout_secs)))
        .http_status_as_error(false)
        .build()
        .into();
    let mut request = agent.post(&url).header("content-type", "application/json");
    if let Some(var) = &chat.api_key_env {
        let key = std::env::var(var).map_err(|_| {
            PlanError::Worker(format!(
                "the planner's API key variable `{var}` is not set on this worker; export it before starting the worker"
            ))
        })?;
        request = request.header("authorization", &format!("Bearer {key}"));
    }
    let unreachable = |e: ureq::Error| {
        PlanError::Endpoint(format!(
            "the planner endpoint {url} did not answer for activity `{name}`: {e}; start it, check `planner.url`, or use planner = \"builtin\""
        ))
    };
    let mut response = request.send(body.as_str()).map_err(unreachable)?;
    let status = response.status();
    let text = response.body_mut().read_to_string().map_err(unreachable)?;
    if !status.is_success() {
        let head: String = text.chars().take(300).collect();
        return Err(PlanError::Endpoint(format!(
            "the planner endpoint {url} answered {status} for activity `{name}`: {head}"
        )));
    }
    let answer: ChatResponse = serde_json::from_str(&text).map_err(|e| {
        PlanError::Endpoint(format!("the planner endpoint {url} sent no chat completion for activity `{name}`: {e}"))
    })?;
    let content = answer.choices.into_iter().next().map(|c| c.message.content).ok_or_else(|| {
        PlanError::Endpoint(format!("the planner endpoint {url} sent no choices for activity `{name}`"))
    })?;
    parse_steps(&content).map_err(|e| {
        PlanError::Endpoint(format!("the planner's answer for activity `{name}` is not a JSON array of skills: {e}"))
    })
}

/// The first JSON array of strings in a model's answer (models like to wrap it in prose or a
/// code fence).
pub fn parse_steps(content: &str) -> Result<Vec<String>, String> {
    let start = content.find('[').ok_or_else(|| format!("no `[` in {content:?}"))?;
    let end = content.rfind(']').filter(|e| *e > start).ok_or_else(|| format!("no `]` in {content:?}"))?;
    serde_json::from_str::<Vec<String>>(&content[start..=end]).map_err(|e| format!("{e} in {content:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_table_plans_and_bad_requests_are_named() {
        let suite = Suite::builtin().expect("suite");
        let plan = Planner::Builtin.plan(&suite, &ActivityRequest::Named("tidy_block".into())).expect("plan");
        assert_eq!(plan.steps, ["open_drawer", "block_on_mat", "close_drawer"]);
        let err = Planner::Builtin.plan(&suite, &ActivityRequest::Named("juggle".into())).expect_err("unknown");
        assert!(matches!(err, PlanError::Invalid(_)), "{err}");
        let err = err.to_string();
        assert!(err.contains("`juggle`") && err.contains("tidy_block"), "{err}");
        let inline = ActivityRequest::Inline(InlineActivity {
            name: "mixed".into(),
            description: "open the drawer, then the door".into(),
            level: Level::MG,
            steps: Some(vec!["open_drawer".into(), "open_door".into()]),
        });
        let err = Planner::Builtin.plan(&suite, &inline).expect_err("open_door is MTG");
        assert!(err.to_string().contains("step `open_door`"), "{err}");
    }

    #[test]
    fn a_models_answer_parses() {
        assert_eq!(parse_steps("Sure:\n```json\n[\"a\", \"b\"]\n```").expect("steps"), ["a", "b"]);
        assert!(parse_steps("no plan").is_err());
    }
}
