# A pack served by `stamp serve` (KServe's ModelServer: REST v2 on 8080, gRPC v2 on 8081, Prometheus at /metrics).
# Build from the repository root with the pack folder copied in (docs/formats/serving.md, section Kubernetes):
#   docker build -f deploy/Dockerfile --build-arg PACK=exports/packs/protocol--agent1-lidar-voxel-attn-det -t stamp-pack .
# The vehicle install: the package without its training side, with the `serve` extra (KServe); no torch (the
# build fails if anything pulls it in).
FROM python:3.11-slim

ARG PACK
WORKDIR /opt/stamp
COPY pyproject.toml README.md ./
COPY stamp_deploy ./stamp_deploy
COPY cli ./cli
COPY zoo ./zoo
RUN pip install --no-cache-dir '.[serve]' && ! pip show torch >/dev/null 2>&1
# KServe's storage initializer puts the model at /mnt/models when the InferenceService names a storageUri;
# a pack baked into the image is served from the same place.
COPY ${PACK} /mnt/models
RUN useradd --uid 1000 --no-create-home stamp
USER 1000
EXPOSE 8080 8081
ENTRYPOINT ["stamp", "serve", "/mnt/models", "--host", "0.0.0.0", "--port", "8080", "--grpc-port", "8081"]
