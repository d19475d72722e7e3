# The facecast analyzer service. Build from the repository root:
#   docker build -f services/analyzer/Dockerfile .
FROM python:3.11-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY facecast ./facecast
COPY protocol ./protocol
COPY enroll ./enroll
COPY services ./services
COPY bench ./bench
RUN pip install --no-cache-dir .
ENTRYPOINT ["facecast"]
CMD ["analyzer", "--help"]
