# augbot in a container: `docker build -t augbot .` then `docker run --rm augbot run --mode sim ...`.
# python:3.11-slim is published for linux/amd64 and linux/arm64 (Raspberry Pi 4/5), and every
# dependency ships wheels for both, so `docker buildx build --platform linux/amd64,linux/arm64 .`
# works as it is; gcc is there only while augbot's own compiled EKF kernel is built, then removed.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/augbot
COPY pyproject.toml setup.py README.md ./
COPY augbot ./augbot
COPY configs ./configs
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install . \
    && (cd / && python -c 'from augbot.estimators.kalman import compiled; assert compiled.KERNEL == "c"') \
    && apt-get purge -y gcc libc6-dev && apt-get autoremove -y && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 --groups dialout augbot \
    && mkdir -p /data && chown augbot:augbot /data

USER augbot
WORKDIR /data
VOLUME ["/data"]
ENTRYPOINT ["augbot"]
CMD ["--help"]
