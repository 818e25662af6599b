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

/// An activity with its steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedActivity {
    /// Its name.
    pub name: String,
    /// What is asked, in words.
    pub description: String,
    /// The level its scenes are drawn from.
    pub level: Level,
    /// Task names, in order.
    pub steps: Vec<String>,
}

/// An activity asked of a chain stage: a name from the suite's table, or a table of its own
/// (`{ name, description, level, steps? }`; without `steps` only the chat planner can plan
/// it).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum ActivityRequest {
    /// A name of the suite's `[activities]`.
    Named(String),
    /// An activity defined in the stage.
    Inline {
        /// Its name.
        name: String,
        /// What is asked.
        description: String,
        /// The level.
        level: Level,
        /// The steps, if the stage gives them.
        #[serde(default)]
        steps: Option<Vec<String>>,
    },
}

impl ActivityRequest {
    /// The request's name.
    pub fn name(&self) -> &str {
        match self {
            ActivityRequest::Named(n) | ActivityRequest::Inline { name: n, .. } => n,
        }
    }
}

/// The settings of a chat-completions planner.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChatPlanner {
    /// The API's base URL, for example `http://127.0.0.1:8000/v1` (`/chat/completions` is
    /// appended).
    pub url: String,
    /// The model name sent with each request.
    pub model: String,
    /// The name of an environment variable holding the API key (sent as a bearer token);
    /// the key itself never goes into a pipeline file.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Seconds to wait for an answer.
    #[serde(default = "default_timeout")]
    pub timeout_secs: u64,
}

fn default_timeout() -> u64 {
    30
}

/// Which planner a chain stage uses.
#[derive(Debug, Clone, PartialEq)]
pub enum Planner {
    /// The suite's `[activities]` table.
    Builtin,
    /// An OpenAI-compatible chat endpoint.
    Chat(ChatPlanner),
}

impl Planner {
    /// From a stage's `planner` parameter: absent or `"builtin"`, or a table
    /// `{ url, model, api_key_env?, timeout_secs? }`.
    pub fn from_param(value: Option<&toml::Value>) -> Result<Self, String> {
        match value {
            None => Ok(Planner::Builtin),
            Some(toml::Value::String(s)) if s == "builtin" => Ok(Planner::Builtin),
            Some(v @ toml::Value::Table(_)) => {
                let chat: ChatPlanner = v.clone().try_into().map_err(|e| {
                    format!("`planner` must be \"builtin\" or {{ url = \"http://...\", model = \"...\" }}: {e}")
                })?;
                if !(chat.url.starts_with("http://") || chat.url.starts_with("https://")) {
                    return Err(format!("`planner.url` is `{}`; give an http:// or https:// base URL", chat.url));
                }
                if chat.timeout_secs == 0 {
                    return Err("`planner.timeout_secs` must be at least 1".into());
                }
                Ok(Planner::Chat(chat))
            }
            Some(other) => {
                Err(format!("`planner` is `{other}`; use \"builtin\" or {{ url = \"http://...\", model = \"...\" }}"))
            }
        }
    }

    /// What the report says the plans came from.
    pub fn describe(&self) -> String {
        match self {
            Planner::Builtin => "builtin".into(),
            Planner::Chat(c) => format!("chat:{}@{}", c.model, c.url),
        }
    }

    /// Plans every activity of `requests` and checks each plan against the suite.
    pub fn plan_all(&self, suite: &Suite, requests: &[ActivityRequest]) -> Result<Vec<PlannedActivity>, String> {
        requests.iter().map(|r| self.plan(suite, r)).collect()
    }

    /// Plans one activity.
    pub fn plan(&self, suite: &Suite, request: &ActivityRequest) -> Result<PlannedActivity, String> {
        let (name, description, level, steps) = resolve(suite, request)?;
        let steps = match (self, steps) {
            (Planner::Builtin, Some(steps)) => steps,
            (Planner::Builtin, None) => {
                return Err(format!(
                    "activity `{name}` gives no `steps`, and the built-in planner only knows the suite's table ({}); give its steps or a chat planner",
                    known(suite)
                ));
            }
            (Planner::Chat(chat), _) => chat.plan(suite, &name, &description, level)?,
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

fn resolve(suite: &Suite, request: &ActivityRequest) -> Result<Resolved, String> {
    match request {
        ActivityRequest::Named(name) => {
            let a = suite.activities.get(name).ok_or_else(|| {
                format!(
                    "activity `{name}` is not in suite `{}`'s table; the activities are {}",
                    suite.name,
                    known(suite)
                )
            })?;
            Ok((name.clone(), a.description.clone(), a.level, Some(a.steps.clone())))
        }
        ActivityRequest::Inline { name, description, level, steps } => {
            Ok((name.clone(), description.clone(), *level, steps.clone()))
        }
    }
}

/// Every step a task of the activity's level, at least one step, at most 12.
pub fn check_plan(suite: &Suite, plan: &PlannedActivity) -> Result<(), String> {
    if plan.steps.is_empty() || plan.steps.len() > 12 {
        return Err(format!("activity `{}` has {} steps; a chain has 1 to 12", plan.name, plan.steps.len()));
    }
    for step in &plan.steps {
        suite
            .check_membership(step, Split::Eval(plan.level))
            .map_err(|e| format!("activity `{}`: step `{step}`: {e}", plan.name))?;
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

impl ChatPlanner {
    /// The question the model gets: the level's tasks as skills, the activity, and the answer's
    /// form.
    pub fn prompt(suite: &Suite, description: &str, level: Level) -> String {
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

    fn plan(&self, suite: &Suite, name: &str, description: &str, level: Level) -> Result<Vec<String>, String> {
        let url = format!("{}/chat/completions", self.url.trim_end_matches('/'));
        let body = ChatRequest {
            model: &self.model,
            temperature: 0.0,
            messages: vec![
                ChatMessage {
                    role: "system",
                    content: "You plan robot activities as sequences of the skills you are given.".into(),
                },
                ChatMessage { role: "user", content: Self::prompt(suite, description, level) },
            ],
        };
        let body = serde_json::to_string(&body).map_err(|e| e.to_string())?;
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(Duration::from_secs(self.timeout_secs)))
            .http_status_as_error(false)
            .build()
            .into();
        let mut request = agent.post(&url).header("content-type", "application/json");
        if let Some(var) = &self.api_key_env {
            let key = std::env::var(var).map_err(|_| {
                format!("the planner's API key variable `{var}` is not set on this worker; export it before starting the worker")
            })?;
            request = request.header("authorization", &format!("Bearer {key}"));
        }
        let unreachable = |e: ureq::Error| {
            format!(
                "the planner endpoint {url} did not answer for activity `{name}`: {e}; start it, check `planner.url`, or use planner = \"builtin\""
            )
        };
        let mut response = request.send(body.as_str()).map_err(unreachable)?;
        let status = response.status();
        let text = response.body_mut().read_to_string().map_err(unreachable)?;
        if !status.is_success() {
            let head: String = text.chars().take(300).collect();
            return Err(format!("the planner endpoint {url} answered {status} for activity `{name}`: {head}"));
        }
        let answer: ChatResponse = serde_json::from_str(&text)
            .map_err(|e| format!("the planner endpoint {url} sent no chat completion for activity `{name}`: {e}"))?;
        let content = answer
            .choices
            .into_iter()
            .next()
            .map(|c| c.message.content)
            .ok_or_else(|| format!("the planner endpoint {url} sent no choices for activity `{name}`"))?;
        parse_steps(&content)
            .map_err(|e| format!("the planner's answer for activity `{name}` is not a JSON array of skills: {e}"))
    }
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
        assert!(err.contains("`juggle`") && err.contains("tidy_block"), "{err}");
        let inline = ActivityRequest::Inline {
            name: "mixed".into(),
            description: "open the drawer, then the door".into(),
            level: Level::MG,
            steps: Some(vec!["open_drawer".into(), "open_door".into()]),
        };
        let err = Planner::Builtin.plan(&suite, &inline).expect_err("open_door is MTG");
        assert!(err.contains("step `open_door`"), "{err}");
    }

    #[test]
    fn planner_parameters_and_answers_parse() {
        assert_eq!(Planner::from_param(None), Ok(Planner::Builtin));
        let v: toml::Value = toml::from_str("p = { url = \"ftp://x\", model = \"m\" }").expect("toml");
        assert!(Planner::from_param(v.get("p")).expect_err("ftp").contains("http://"));
        let v: toml::Value = toml::from_str("p = { url = \"http://x/v1\", modle = \"m\" }").expect("toml");
        assert!(Planner::from_param(v.get("p")).expect_err("typo").contains("modle"));
        assert_eq!(parse_steps("Sure:\n```json\n[\"a\", \"b\"]\n```").expect("steps"), ["a", "b"]);
        assert!(parse_steps("no plan").is_err());
    }
}
