# laser2vec on PostgreSQL 15: the extension, ONNX Runtime and the shipped model bundle.
# Built with the same scripts/setup.sh the tests exercise (no separate install path).
#   docker build -f docker/Dockerfile -t laser2vec .
#   docker compose -f docker/compose.yaml up
FROM debian:12 AS build
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      ca-certificates curl build-essential git python3 python3-pip unzip sudo \
 && rm -rf /var/lib/apt/lists/*
RUN curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal --default-toolchain 1.95.0
ENV PATH=/root/.cargo/bin:$PATH \
    L2V_SKIP_PYTHON=1
WORKDIR /src/laser2vec
COPY Cargo.toml Cargo.lock laser2vec.control ./
COPY crates crates
COPY src src
COPY sql sql
COPY models models
COPY docs docs
COPY scripts scripts
RUN bash scripts/setup.sh

FROM postgres:15-bookworm
COPY --from=build /usr/lib/postgresql/15/lib/laser2vec.so /usr/lib/postgresql/15/lib/
COPY --from=build /usr/lib/postgresql/15/lib/laser2vec /usr/lib/postgresql/15/lib/laser2vec
COPY --from=build /usr/share/postgresql/15/extension/laser2vec* /usr/share/postgresql/15/extension/
COPY docker/init-laser2vec.sql /docker-entrypoint-initdb.d/
