# Prometheus in the Compose deployment: every lidarfleet process's /metrics. A robot's processes
# share its simulator container's network namespace, so they are reached by that container's
# name, each on its own port (9101 sim, 9102 preprocess, 9103 safety, 9104 localise).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: base
    static_configs:
      - targets: ["router:9100", "monitor:9100"]
        labels: {host: base}
      # r2's localiser runs on the base station (compose.yaml).
      - targets: ["r2-localise:9104"]
        labels: {host: base}
  - job_name: r1
    static_configs:
      - targets: ["r1-sim:9101", "r1-sim:9102", "r1-sim:9103", "r1-sim:9104"]
        labels: {host: r1}
  - job_name: r2
    static_configs:
      - targets: ["r2-sim:9101", "r2-sim:9102", "r2-sim:9103"]
        labels: {host: r2}
