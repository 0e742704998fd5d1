# One pack as a KServe InferenceService with a custom predictor (the image of deploy/Dockerfile).
# REST v2 on 8080 (the port KServe routes), Prometheus scraped from /metrics on the same port. Knative routes one
# port per container: for gRPC v2 through the ingress, deploy a second InferenceService whose port is
# `{name: h2c, containerPort: 8081}` (the server listens on both).
# Documented, not run here; see docs/formats/serving.md, section Kubernetes.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: stamp-protocol-agent1
  annotations:
    serving.kserve.io/enable-prometheus-scraping: "true"
    prometheus.kserve.io/port: "8080"
    prometheus.kserve.io/path: "/metrics"
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    scaleMetric: concurrency
    scaleTarget: 2          # a CPU replica runs about two inferences at once
    containers:
      - name: kserve-container
        image: registry.example.com/stamp-pack:0.1.0
        args: ["--threads", "2"]
        ports:
          - name: http1
            containerPort: 8080
            protocol: TCP
        env:
          - name: OMP_NUM_THREADS
            value: "2"
        resources:
          requests: {cpu: "2", memory: 1Gi}
          limits: {cpu: "2", memory: 2Gi}
        readinessProbe:
          httpGet: {path: /v2/health/ready, port: 8080}
        livenessProbe:
          httpGet: {path: /v2/health/live, port: 8080}
