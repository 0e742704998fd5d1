# A pack served by `stamp serve` (KServe's ModelServer: REST v2 on 8080, gRPC v2 on 8081, Prometheus at /metrics).
# Build from the repository root with the pack folder copied in (docs/formats/serving.md, section Kubernetes):
#   docker build -f deploy/Dockerfile --build-arg PACK=exports/packs/protocol--agent1-lidar-voxel-attn-det -t stamp-pack .
# The image holds no torch at run time: the vehicle runtime and the server need numpy, onnxruntime and KServe only.
FROM python:3.11-slim

ARG PACK
WORKDIR /opt/stamp
COPY pyproject.toml README.md ./
COPY stamp_deploy ./stamp_deploy
COPY cli ./cli
COPY zoo ./zoo
# torch is a dependency of the package as a whole; the CPU wheel keeps the image small, and `stamp serve` never
# imports it.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch \
    && pip install --no-cache-dir '.[serve]'
# KServe's storage initializer puts the model at /mnt/models when the InferenceService names a storageUri;
# a pack baked into the image is served from the same place.
COPY ${PACK} /mnt/models
RUN useradd --uid 1000 --no-create-home stamp
USER 1000
EXPOSE 8080 8081
ENTRYPOINT ["stamp", "serve", "/mnt/models", "--host", "0.0.0.0", "--port", "8080", "--grpc-port", "8081"]
