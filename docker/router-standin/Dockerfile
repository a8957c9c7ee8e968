# STAND-IN for eclipse/zenoh (zenohd), built by tests/compose_real for machines that reach no image registry:
# the facefind image's Python router behind zenohd's command-line flags (see zenohd here). Not the official image.
ARG FACEFIND_IMAGE=facefind:latest
FROM ${FACEFIND_IMAGE}
ARG STANDIN_HASH=unknown
LABEL org.facefind.standin="true" \
      org.facefind.standin.for="eclipse/zenoh" \
      org.facefind.standin.hash="${STANDIN_HASH}" \
      org.opencontainers.image.description="STAND-IN for eclipse/zenoh: the facefind Python router behind zenohd's flags; not the official image"
COPY zenohd /usr/local/bin/zenohd
ENTRYPOINT ["zenohd"]
CMD []
