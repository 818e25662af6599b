#!/usr/bin/env python3
"""Writes the Grafana dashboards of gen2act (dashboards/grafana/*.json) and a drawing of
each one's panel layout (docs/grafana-*.svg).

The dashboards are data, generated here so that panel ids stay unique, every query goes
through the same datasource and cluster variables, and the layout drawing cannot drift
from the JSON. `tests/dashboards.rs` checks the committed files against a live cluster's
`/metrics`. Run `python3 dashboards/generate.py` after editing, and commit its output.
"""

import json
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
DS = {"type": "prometheus", "uid": "${datasource}"}
C = 'cluster=~"$cluster"'


def templating():
    return {
        "list": [
            {
                "name": "datasource",
                "label": "Data source",
                "type": "datasource",
                "query": "prometheus",
                "current": {},
                "hide": 0,
            },
            {
                "name": "cluster",
                "label": "Cluster",
                "type": "query",
                "datasource": DS,
                "query": {"query": "label_values(up, cluster)", "refId": "cluster"},
                "definition": "label_values(up, cluster)",
                "refresh": 2,
                "includeAll": True,
                "multi": True,
                "allValue": ".*",
                "current": {},
                "hide": 0,
                "sort": 1,
            },
        ]
    }


class Board:
    def __init__(self, uid, title, description):
        self.uid, self.title, self.description = uid, title, description
        self.panels, self.x, self.y, self.row_h = [], 0, 0, 0
        self.annotations = []

    def panel(self, title, targets, kind="timeseries", w=12, h=8, unit=None, description="", overrides=None, stack=False):
        if self.x + w > 24:
            self.x, self.y = 0, self.y + self.row_h
            self.row_h = 0
        defaults = {"custom": {}}
        if unit:
            defaults["unit"] = unit
        if stack:
            defaults["custom"]["stacking"] = {"mode": "normal", "group": "A"}
        p = {
            "id": len(self.panels) + 1,
            "type": kind,
            "title": title,
            "description": description,
            "datasource": DS,
            "gridPos": {"x": self.x, "y": self.y, "w": w, "h": h},
            "fieldConfig": {"defaults": defaults, "overrides": overrides or []},
            "options": {"legend": {"displayMode": "list", "placement": "bottom"}} if kind == "timeseries" else {},
            "targets": [
                {"refId": chr(ord("A") + i), "datasource": DS, "expr": expr, "legendFormat": legend}
                for i, (expr, legend) in enumerate(targets)
            ],
        }
        self.panels.append(p)
        self.x += w
        self.row_h = max(self.row_h, h)

    def annotate(self, name, expr, colour):
        self.annotations.append(
            {
                "name": name,
                "datasource": DS,
                "enable": True,
                "iconColor": colour,
                "expr": expr,
                "step": "30s",
                "titleFormat": name,
                "textFormat": "{{kind}}",
            }
        )

    def json(self):
        return {
            "uid": self.uid,
            "title": self.title,
            "description": self.description,
            "tags": ["gen2act"],
            "schemaVersion": 39,
            "version": 1,
            "editable": True,
            "refresh": "10s",
            "time": {"from": "now-1h", "to": "now"},
            "timezone": "browser",
            "templating": templating(),
            "annotations": {"list": self.annotations},
            "panels": self.panels,
        }


def quantiles(metric, by, scale=""):
    return [
        (f'{scale}histogram_quantile({q}, sum by (le{", " + by if by else ""}) (rate({metric}_bucket{{{C}}}[5m])))',
         f"p{int(q * 100)}{(' {{' + by + '}}') if by else ''}")
        for q in (0.5, 0.9, 0.99)
    ]


def scheduler():
    b = Board("g2a-scheduler", "gen2act / Scheduler", "Tasks, queue, leases, fencing and the store of the coordinator.")
    b.annotate(
        "failed attempts",
        f'sum by (kind) (increase(g2a_task_attempts_total{{{C}, outcome="failed"}}[1m])) > 0',
        "orange",
    )
    b.panel("Tasks by state", [(f"sum by (state) (g2a_tasks{{{C}}})", "{{state}}")], stack=True)
    b.panel("Tasks by kind and state", [(f"sum by (kind, state) (g2a_tasks{{{C}}})", "{{kind}} {{state}}")])
    b.panel("Queue depth (runnable, waiting for a worker)", [(f"sum by (kind) (g2a_queue_depth{{{C}}})", "{{kind}}")])
    b.panel(
        "Attempts ended per second, by outcome",
        [(f"sum by (outcome) (rate(g2a_task_attempts_total{{{C}}}[1m]))", "{{outcome}}")],
        unit="ops",
    )
    b.panel(
        "Retries and lease expiries per second",
        [
            (f"sum(rate(g2a_task_retries_total{{{C}}}[1m]))", "retries"),
            (f"sum(rate(g2a_lease_expiries_total{{{C}}}[1m]))", "lease expiries"),
        ],
        w=8,
        unit="ops",
    )
    b.panel(
        "Stale heartbeats and reports refused (fencing)",
        [(f"sum(increase(g2a_stale_reports_refused_total{{{C}}}[5m]))", "refused in 5 min")],
        w=8,
    )
    b.panel(
        "Calls refused for their proof (token, lease secret), by call",
        [(f"sum by (call) (increase(g2a_auth_refused_total{{{C}}}[5m]))", "{{call}}")],
        w=8,
    )
    b.panel("Task duration by kind", quantiles("g2a_task_duration_seconds", "kind"), unit="s")
    b.panel("Store commit latency (write + flush)", quantiles("g2a_store_commit_seconds", ""), unit="s")
    b.panel(
        "Artifact bytes per second",
        [
            (f"sum(rate(g2a_artifact_bytes_in_total{{{C}}}[1m]))", "in"),
            (f"sum(rate(g2a_artifact_bytes_out_total{{{C}}}[1m]))", "out"),
        ],
        unit="Bps",
    )
    b.panel("Pipelines", [(f"sum(g2a_pipelines{{{C}}})", "pipelines")], kind="stat", w=12, h=4)
    b.panel(
        "Calls refused or cut by a limit, by limit",
        [(f"sum by (limit) (increase(g2a_limit_hits_total{{{C}}}[5m]))", "{{limit}}")],
        w=12,
        h=4,
    )
    return b


def workers():
    b = Board("g2a-workers", "gen2act / Workers", "Liveness, slots, throughput and the simulator of the workers.")
    b.panel("Workers alive", [(f'sum(g2a_workers_alive{{{C}, job="g2a-coordinator"}})', "alive")], kind="stat", w=6, h=4)
    b.panel(
        "Workers lost (scrape down)",
        [(f'count(up{{{C}, job="g2a-worker"}} == 0) or vector(0)', "lost")],
        kind="stat",
        w=6,
        h=4,
    )
    b.panel(
        "Cache hit ratio",
        [
            (
                f"sum(rate(g2a_worker_cache_hits_total{{{C}}}[5m])) / "
                f"clamp_min(sum(rate(g2a_worker_cache_hits_total{{{C}}}[5m])) + sum(rate(g2a_worker_cache_misses_total{{{C}}}[5m])), 1e-9)",
                "hits",
            )
        ],
        kind="stat",
        w=12,
        h=4,
        unit="percentunit",
    )
    b.panel(
        "Slots used vs capacity",
        [
            (f'sum(g2a_worker_slots_used{{{C}, job="g2a-coordinator"}})', "used"),
            (f'sum(g2a_worker_slots{{{C}, job="g2a-coordinator"}})', "capacity"),
        ],
        overrides=[
            {
                "matcher": {"id": "byName", "options": "capacity"},
                "properties": [
                    {"id": "custom.lineStyle", "value": {"fill": "dash", "dash": [10, 10]}},
                    {"id": "custom.fillOpacity", "value": 0},
                    {"id": "color", "value": {"mode": "fixed", "fixedColor": "red"}},
                ],
            }
        ],
    )
    b.panel(
        "Busy slots per worker",
        [
            (f'sum by (worker) (g2a_worker_slots_busy{{{C}, job="g2a-worker"}})', "{{worker}} busy"),
            (f'sum by (worker) (g2a_worker_slots{{{C}, job="g2a-worker"}})', "{{worker}} slots"),
        ],
    )
    b.panel(
        "Completed attempts per second, per worker",
        [(f'sum by (worker) (rate(g2a_worker_tasks_total{{{C}, outcome="completed"}}[5m]))', "{{worker}}")],
        unit="ops",
    )
    b.panel(
        "Failed attempts per second, per worker",
        [(f'sum by (worker) (rate(g2a_worker_tasks_total{{{C}, outcome="failed"}}[5m]))', "{{worker}}")],
        unit="ops",
    )
    b.panel(
        "Simulator steps per second, per worker",
        [
            (f"sum by (worker) (rate(g2a_sim_physics_steps_total{{{C}}}[1m]))", "{{worker}} physics"),
            (f"sum by (worker) (rate(g2a_sim_control_steps_total{{{C}}}[1m]))", "{{worker}} control (3 Hz)"),
        ],
    )
    b.panel("Render time per frame", quantiles("g2a_sim_render_seconds", "worker"), unit="s")
    b.panel(
        "Episodes and pairs per minute",
        [
            (f"60 * sum(rate(g2a_sim_episodes_total{{{C}}}[5m]))", "episodes"),
            (f"60 * sum(rate(g2a_sim_pairs_total{{{C}}}[5m]))", "human-video pairs"),
        ],
    )
    b.panel(
        "Worker artifact bytes per second",
        [
            (f"sum by (worker) (rate(g2a_worker_artifact_bytes_in_total{{{C}}}[1m]))", "{{worker}} down"),
            (f"sum by (worker) (rate(g2a_worker_artifact_bytes_out_total{{{C}}}[1m]))", "{{worker}} up"),
        ],
        unit="Bps",
    )
    b.panel("Attempt duration on workers", quantiles("g2a_worker_task_duration_seconds", "kind"), unit="s")
    b.panel("Policy inference latency (one action chunk)", quantiles("g2a_policy_inference_seconds", "worker"), unit="s")
    b.panel(
        "Finished attempts waiting for the coordinator (outbox), per worker",
        [(f'sum by (worker) (g2a_worker_outbox_attempts{{{C}, job="g2a-worker"}})', "{{worker}}")],
    )
    return b


def training():
    b = Board("g2a-training", "gen2act / Training", "Loss curves, throughput and checkpoints of the train tasks.")
    b.panel(
        "Behaviour-cloning loss per run",
        [(f'max by (task) (g2a_train_loss{{{C}, kind="bc"}})', "{{task}}")],
    )
    b.panel(
        "Track loss per run",
        [(f'max by (task) (g2a_train_loss{{{C}, kind="track"}})', "{{task}}")],
    )
    b.panel(
        "Training samples per second",
        [(f"max by (task, worker) (g2a_train_samples_per_second{{{C}}})", "{{task}} on {{worker}}")],
    )
    b.panel("Optimizer steps", [(f"max by (task) (g2a_train_step{{{C}}})", "{{task}}")])
    b.panel(
        "Gradient norm per run (all gradients together, before clipping)",
        [(f"max by (task) (g2a_train_grad_norm{{{C}}})", "{{task}}")],
    )
    b.panel("Checkpoint write + upload time", quantiles("g2a_train_checkpoint_seconds", "worker"), unit="s")
    return b


def evaluation():
    b = Board("g2a-evaluation", "gen2act / Evaluation", "Success per policy and level with 95% Wilson bounds, and episode rate.")
    s = f'sum by (policy, level) (g2a_eval_episodes_total{{{C}, outcome="success"}})'
    n = f"sum by (policy, level) (g2a_eval_episodes_total{{{C}}})"
    z2 = "3.8415"
    p = f"({s} / {n})"
    centre = f"(({p} + {z2} / (2 * {n})) / (1 + {z2} / {n}))"
    half = f"(1.96 * sqrt({p} * (1 - {p}) / {n} + {z2} / (4 * {n} * {n})) / (1 + {z2} / {n}))"
    b.panel(
        "Success rate per policy and level",
        [(p, "{{policy}} {{level}}")],
        kind="bargauge",
        w=12,
        h=10,
        unit="percentunit",
    )
    b.panel(
        "Success rate with 95% Wilson interval",
        [
            (p, "{{policy}} {{level}} rate"),
            (f"clamp_min({centre} - {half}, 0)", "{{policy}} {{level}} low"),
            (f"clamp_max({centre} + {half}, 1)", "{{policy}} {{level}} high"),
        ],
        kind="table",
        w=12,
        h=10,
        unit="percentunit",
    )
    b.panel(
        "Episodes per hour",
        [(f"3600 * sum by (policy) (rate(g2a_eval_episodes_total{{{C}}}[10m]))", "{{policy}}")],
        w=12,
    )
    b.panel("Episodes so far", [(n, "{{policy}} {{level}}")], kind="table", w=12)
    b.panel("Policy inference latency", quantiles("g2a_policy_inference_seconds", ""), unit="s", w=24)
    return b


def svg(board):
    """A drawing of the panel grid (24 columns; one row unit = 30 px)."""
    cw, rh, pad = 40, 30, 4
    height = max(p["gridPos"]["y"] + p["gridPos"]["h"] for p in board["panels"]) * rh + 40
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{24 * cw}" height="{height}" font-family="sans-serif">',
        f'<rect width="100%" height="100%" fill="#181b1f"/>',
        f'<text x="8" y="24" fill="#ccccdc" font-size="16">{board["title"]} (variables: data source, cluster)</text>',
    ]
    for p in board["panels"]:
        g = p["gridPos"]
        x, y, w, h = g["x"] * cw + pad, g["y"] * rh + 36 + pad, g["w"] * cw - 2 * pad, g["h"] * rh - 2 * pad
        title = p["title"].replace("&", "&amp;").replace("<", "&lt;")
        out.append(f'<rect x="{x}" y="{y}" width="{w}" height="{h}" rx="4" fill="#22252b" stroke="#2f3238"/>')
        out.append(f'<text x="{x + 8}" y="{y + 18}" fill="#ccccdc" font-size="12">{p["id"]}. {title}</text>')
        names = sorted(set(re.findall(r"g2a_[a-z_]+", " ".join(t["expr"] for t in p["targets"]))))
        out.append(f'<text x="{x + 8}" y="{y + 36}" fill="#8e8e9a" font-size="10">{p["type"]}: {", ".join(names)}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def main():
    out = ROOT / "dashboards" / "grafana"
    out.mkdir(parents=True, exist_ok=True)
    docs = ROOT / "docs"
    docs.mkdir(exist_ok=True)
    for name, make in (("scheduler", scheduler), ("workers", workers), ("training", training), ("evaluation", evaluation)):
        board = make().json()
        (out / f"{name}.json").write_text(json.dumps(board, indent=2) + "\n")
        (docs / f"grafana-{name}.svg").write_text(svg(board))
        print(f"wrote dashboards/grafana/{name}.json and docs/grafana-{name}.svg ({len(board['panels'])} panels)")


if __name__ == "__main__":
    main()
