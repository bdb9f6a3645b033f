# Ray Serve config for a running cluster:  serve deploy deploy/ray/serve_config.yaml
# (or `serve run deploy/ray/serve_config.yaml` to try it in the foreground).
# `args` are the service's settings (as for `dwam serve`), plus replicas and threads per replica.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0   # inside a cluster the proxy must be reachable; set DWAM_API_KEY (api_key below)
  port: 8000
applications:
  - name: dwam
    route_prefix: /
    import_path: service.ray.app:app_builder
    args:
      checkpoint: checkpoints/default
      replicas: 2
      threads_per_replica: 2
      max_batch_size: 32
      max_wait_ms: 5
      queue_size: 256
      # api_key: set through the environment of the Ray nodes instead (DWAM_API_KEY)
