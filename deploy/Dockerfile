# Multi-stage build of the commonfate server and worker images.
#   docker build -f deploy/Dockerfile --target server -t commonfate-server .
#   docker build -f deploy/Dockerfile --target worker -t commonfate-worker .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# The worker image carries the simulated robot too (`COMMONFATE_ROBOT=sim`, the compose
# file's sim-worker); a robot PC built with plain `cargo install --path worker` has no simulator.
RUN cargo build --release --locked --bin commonfate --bin commonfate-server \
 && cargo build --release --locked -p commonfate-worker --features sim --bin commonfate-worker \
 && mkdir -p /out \
 && cp target/release/commonfate target/release/commonfate-server \
       target/release/commonfate-worker /out/

FROM debian:bookworm-slim AS server
RUN useradd --system --home /var/lib/commonfate commonfate \
 && mkdir -p /var/lib/commonfate && chown commonfate /var/lib/commonfate
COPY --from=build /out/commonfate /out/commonfate-server /usr/local/bin/
USER commonfate
ENV COMMONFATE_DATA=/var/lib/commonfate COMMONFATE_ADDR=0.0.0.0:8080
VOLUME /var/lib/commonfate
EXPOSE 8080
ENTRYPOINT ["/usr/local/bin/commonfate-server"]

FROM debian:bookworm-slim AS worker
RUN useradd --system --home /var/lib/commonfate-worker commonfate \
 && mkdir -p /var/lib/commonfate-worker && chown commonfate /var/lib/commonfate-worker
COPY --from=build /out/commonfate-worker /usr/local/bin/
USER commonfate
ENV COMMONFATE_SPOOL=/var/lib/commonfate-worker/spool COMMONFATE_QUIET=true
VOLUME /var/lib/commonfate-worker
ENTRYPOINT ["/usr/local/bin/commonfate-worker"]
