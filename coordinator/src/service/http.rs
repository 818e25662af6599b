//! The coordinator's HTTP side: `/metrics`, Prometheus service discovery of the workers,
//! the web dashboard (its files compiled in) and its read-only JSON API, Table 1 from the
//! `report` crate.

use std::sync::Arc;

use protocol::msg::{Control, ControlReply};

use super::Shared;

/// The web dashboard's files, compiled in: it loads nothing from anywhere else.
const DASHBOARD_HTML: &str = include_str!("../../../dashboards/web/index.html");
const DASHBOARD_JS: &str = include_str!("../../../dashboards/web/app.js");
const DASHBOARD_CSS: &str = include_str!("../../../dashboards/web/style.css");

/// The largest artifact `/api/json/{id}` serves (records and manifests, not episodes).
const JSON_LIMIT: u64 = 16 << 20;

impl Shared {
    /// Pipelines with their specs (the stage DAG) for the dashboard.
    fn pipelines_json(&self) -> serde_json::Value {
        let Ok(core) = self.core() else { return serde_json::Value::Null };
        let list: Vec<serde_json::Value> = core
            .sched
            .state()
            .pipelines
            .iter()
            .map(
                |(name, p)| serde_json::json!({"name": name, "revision": p.revision, "order": p.order, "spec": p.spec}),
            )
            .collect();
        serde_json::Value::Array(list)
    }

    /// Artifacts made by tasks of `kind`, with their producing task.
    fn outputs_json(&self, kind: &str) -> serde_json::Value {
        let Ok(list) = self.blobs.list() else { return serde_json::Value::Null };
        let Ok(core) = self.core() else { return serde_json::Value::Null };
        let out: Vec<serde_json::Value> = list
            .into_iter()
            .filter_map(|(id, size)| {
                let l = core.store.lineage(&id).ok().flatten()?;
                (l.kind == kind)
                    .then(|| serde_json::json!({"id": id, "task": l.task, "size_bytes": size, "at_ms": l.at_ms}))
            })
            .collect();
        serde_json::Value::Array(out)
    }

    /// Table 1 of `pipeline` as the report prints it, from the report crate's one reading of
    /// the store (the markdown report's own): the dashboard shows these cells.
    fn report_json(
        &self,
        pipeline: Option<&String>,
    ) -> Result<axum::Json<serde_json::Value>, (axum::http::StatusCode, String)> {
        use axum::http::StatusCode;
        let name =
            pipeline.ok_or((StatusCode::BAD_REQUEST, "give the pipeline: /api/report?pipeline=NAME".to_string()))?;
        let status = |e: &report::CollectError| match e {
            report::CollectError::NoPipeline(_) | report::CollectError::Empty { .. } => StatusCode::NOT_FOUND,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let r = report::collect(self, name).and_then(|c| c.report(name)).map_err(|e| (status(&e), e.to_string()))?;
        Ok(axum::Json(serde_json::json!({
            "pipeline": name,
            "episodes": r.episodes,
            "generators": r.generators,
            "table1": r.table1_text(),
        })))
    }

    /// A stored artifact's bytes, refused past [`JSON_LIMIT`].
    fn small_artifact(&self, id: &str) -> Result<(protocol::ArtifactId, Vec<u8>), (axum::http::StatusCode, String)> {
        use axum::http::StatusCode;
        let id = protocol::ArtifactId::try_from(id.to_string()).map_err(|e| (StatusCode::BAD_REQUEST, e))?;
        let size = self
            .blobs
            .size(&id)
            .map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
            .ok_or_else(|| (StatusCode::NOT_FOUND, format!("no artifact {id}")))?;
        if size > JSON_LIMIT {
            return Err((
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("artifact {id} is {size} bytes; this endpoint serves records and previews"),
            ));
        }
        let bytes = self.blobs.get(&id).map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
        Ok((id, bytes))
    }

    /// A small JSON artifact's bytes (refused for other artifacts).
    fn json_artifact(&self, id: &str) -> Result<Vec<u8>, (axum::http::StatusCode, String)> {
        let (id, bytes) = self.small_artifact(id)?;
        if serde_json::from_slice::<serde::de::IgnoredAny>(&bytes).is_err() {
            return Err((axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE, format!("artifact {id} is not JSON")));
        }
        Ok(bytes)
    }

    /// A PNG artifact's bytes (episode previews).
    fn png_artifact(&self, id: &str) -> Result<Vec<u8>, (axum::http::StatusCode, String)> {
        let (id, bytes) = self.small_artifact(id)?;
        if !bytes.starts_with(b"\x89PNG") {
            return Err((axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE, format!("artifact {id} is not a PNG image")));
        }
        Ok(bytes)
    }
}

/// The live coordinator as the report reads a store: its read calls, and its artifacts.
impl report::Store for Shared {
    fn call(&self, call: &Control) -> Result<ControlReply, Box<dyn std::error::Error + Send + Sync>> {
        if call.mutates() {
            return Ok(ControlReply::Refused("the report only reads".into()));
        }
        Ok(self.answer(call.clone()))
    }

    fn bytes(&self, id: &protocol::ArtifactId) -> Result<Vec<u8>, Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.blobs.get(id)?)
    }
}

fn asset(
    content_type: &'static str,
    body: &'static str,
) -> ([(axum::http::header::HeaderName, &'static str); 2], &'static str) {
    ([(axum::http::header::CONTENT_TYPE, content_type), (axum::http::header::CACHE_CONTROL, "no-cache")], body)
}

pub(super) fn http_routes(shared: Arc<Shared>) -> axum::Router {
    use axum::extract::{Path, Query};
    use axum::routing::get;
    let (m, sd, st, wk, pl, out, js, rp) = (
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
        shared.clone(),
    );
    let img = shared;
    axum::Router::new()
        .route("/", get(|| async { asset("text/html; charset=utf-8", DASHBOARD_HTML) }))
        .route("/assets/app.js", get(|| async { asset("text/javascript; charset=utf-8", DASHBOARD_JS) }))
        .route("/assets/style.css", get(|| async { asset("text/css; charset=utf-8", DASHBOARD_CSS) }))
        .route(
            "/metrics",
            get(move || {
                let m = m.clone();
                async move {
                    if let Ok(core) = m.core() {
                        m.metrics.refresh(&core.sched);
                    }
                    telemetry::metrics_response(&m.metrics.registry)
                }
            }),
        )
        .route(
            "/sd",
            get(move || {
                let sd = sd.clone();
                async move { axum::Json(sd.service_discovery()) }
            }),
        )
        .route(
            "/api/status",
            get(move || {
                let st = st.clone();
                async move { axum::Json(st.status(None, false).ok()) }
            }),
        )
        .route(
            "/api/workers",
            get(move || {
                let wk = wk.clone();
                async move { axum::Json(wk.workers().ok()) }
            }),
        )
        .route(
            "/api/pipelines",
            get(move || {
                let pl = pl.clone();
                async move { axum::Json(pl.pipelines_json()) }
            }),
        )
        .route(
            "/api/outputs",
            get(move |Query(q): Query<std::collections::BTreeMap<String, String>>| {
                let out = out.clone();
                async move { axum::Json(out.outputs_json(q.get("kind").map_or("", String::as_str))) }
            }),
        )
        .route(
            "/api/report",
            get(move |Query(q): Query<std::collections::BTreeMap<String, String>>| {
                let rp = rp.clone();
                async move { rp.report_json(q.get("pipeline")) }
            }),
        )
        .route(
            "/api/json/{id}",
            get(move |Path(id): Path<String>| {
                let js = js.clone();
                async move {
                    js.json_artifact(&id).map(|b| ([(axum::http::header::CONTENT_TYPE, "application/json")], b))
                }
            }),
        )
        .route(
            "/api/image/{id}",
            get(move |Path(id): Path<String>| {
                let img = img.clone();
                async move { img.png_artifact(&id).map(|b| ([(axum::http::header::CONTENT_TYPE, "image/png")], b)) }
            }),
        )
}
