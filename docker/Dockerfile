# atlasmorph: one image for `serve` (API + in-process workers) and `worker` (workers only).
# Build from the repository root:  docker build -f docker/Dockerfile -t atlasmorph .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin atlasmorph

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /data atlasmorph && mkdir -p /data && chown atlasmorph /data
COPY --from=build /src/target/release/atlasmorph /usr/local/bin/atlasmorph
USER 10001
VOLUME /data
EXPOSE 8080
ENV ATLASMORPH_DATA_DIR=/data ATLASMORPH_LISTEN=0.0.0.0:8080 ATLASMORPH_LOG_JSON=true
# A non-loopback address needs API tokens: create one first, with the same data folder or database:
#   docker run --rm -v am:/data atlasmorph token create --tenant my-hospital
ENTRYPOINT ["atlasmorph"]
CMD ["serve"]
