# placemap: build in the full Rust image, run in a slim one as a non-root user.
# docker build -t placemap . && docker run -p 8080:8080 -p 50051:50051 \
#   -e PLACEMAP_ADMIN_KEYS=change-me -v placemap-data:/data placemap

FROM rust:1.95-bookworm AS build
WORKDIR /src
# the manifests first, so that the dependency layer is cached across edits
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
COPY migrations ./migrations
COPY src ./src
# the shipped default model is compiled in (`serve --model default`)
COPY models ./models
RUN cargo build --release --locked --bin placemap \
    && strip target/release/placemap

FROM debian:bookworm-slim AS runtime
RUN groupadd --system --gid 10001 placemap \
    && useradd --system --uid 10001 --gid placemap --home-dir /data --shell /usr/sbin/nologin placemap \
    && mkdir -p /data \
    && chown placemap:placemap /data
COPY --from=build /src/target/release/placemap /usr/local/bin/placemap
USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
# all interfaces inside the container: API keys are then required
# (PLACEMAP_ADMIN_KEYS, PLACEMAP_READ_KEYS), or the server refuses to start
ENV PLACEMAP_DATA=/data \
    PLACEMAP_REST_ADDR=0.0.0.0:8080 \
    PLACEMAP_GRPC_ADDR=0.0.0.0:50051 \
    RUST_LOG=info
EXPOSE 8080 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["placemap", "healthcheck"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["placemap"]
CMD ["serve"]
