# Prometheus scrape configuration for a gen2act cluster.
#
# The coordinator is scraped directly; the workers are discovered through the
# coordinator's HTTP service discovery (`/sd`): every live worker announces its metrics
# address when it joins, so a new worker is scraped without editing this file.
# Replace 127.0.0.1:9464 with the coordinator's `--http` address, and `g2a` with the
# cluster's name (`--cluster`; the workers' targets carry it from `/sd`).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: g2a-coordinator
    static_configs:
      - targets: ["127.0.0.1:9464"]
        labels:
          cluster: g2a
  - job_name: g2a-worker
    http_sd_configs:
      - url: http://127.0.0.1:9464/sd
        refresh_interval: 5s
