# KubeRay RayService for discrete-wam: a CPU image built from the repository's Dockerfile
# (`docker build --build-arg EXTRAS=ray -t REGISTRY/dwam:0.1.0 .`, pushed where the cluster can pull it), a head node and
# a worker group, model replicas autoscaled on ongoing requests, readiness on /readyz.
#   kubectl apply -f deploy/ray/rayservice.yaml
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: dwam
spec:
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
    applications:
      - name: dwam
        route_prefix: /
        import_path: service.ray.app:app_builder
        args:
          checkpoint: /app/checkpoints/default
          replicas: 2
          threads_per_replica: 2
          max_batch_size: 32
          max_wait_ms: 5
          queue_size: 256
        deployments:
          - name: Model
            autoscaling_config:
              min_replicas: 1
              max_replicas: 8
              target_ongoing_requests: 16
  rayClusterConfig:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: 127.0.0.1
        num-cpus: "0"   # the head runs the controller and proxy, no replicas
      template:
        spec:
          containers:
            - name: ray-head
              image: REGISTRY/dwam:0.1.0
              env:
                - name: DWAM_API_KEY
                  valueFrom: {secretKeyRef: {name: dwam, key: api-key}}
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8000, name: serve}
              readinessProbe:
                httpGet: {path: /readyz, port: 8000}
                periodSeconds: 5
    workerGroupSpecs:
      - groupName: cpu
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: REGISTRY/dwam:0.1.0
                env:
                  - name: DWAM_API_KEY
                    valueFrom: {secretKeyRef: {name: dwam, key: api-key}}
                resources:
                  requests: {cpu: "4", memory: 8Gi}
                  limits: {cpu: "4", memory: 8Gi}
