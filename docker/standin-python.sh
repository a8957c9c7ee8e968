#!/usr/bin/env bash
# Builds facefind-standin/python:3.11-slim, a STAND-IN for the official python:3.11-slim image, for machines
# that reach no image registry (CI here). It is Debian bookworm (whose python3 is 3.11) from Debian's own
# packages, plus the machine's CPU torch wheel, installed the way the Makefile does (`pip install torch==2.13.0`
# finds it on the local disk). It is NOT the official image and is labelled so.
#
# Cached: when an image with this tag carries the same content hash (this script + the torch wheel), it is
# reused and nothing is built. Needs root, debootstrap and a running dockerd. Prints the image tag.
set -euo pipefail
TAG=${FACEFIND_STANDIN_PYTHON:-facefind-standin/python:3.11-slim}
TORCH=torch==2.13.0
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
HOST_PY=${HOST_PYTHON:-python3}

work=$(mktemp -d "${TMPDIR:-/tmp}/facefind-standin.XXXXXX")
cleanup() { rm -rf "$work"; }
trap cleanup EXIT

# torch and its pure-Python dependencies, from wherever this machine's pip finds them (a local find-links
# folder here), so the chroot needs no network for them.
"$HOST_PY" -m pip download -q --dest "$work/wheels" "$TORCH" 2>&1 | grep -v '^WARNING: Location' >&2 || true
[[ -n "$(ls "$work/wheels" | grep '^torch-')" ]] || { echo "standin-python: pip found no $TORCH wheel" >&2; exit 1; }
# The content hash: this script's commands (not its comments) and the torch wheel's name.
hash=$( { grep -v '^[[:space:]]*#' "$0"; ls -1 "$work/wheels" | grep '^torch-'; } | sha256sum | cut -c1-16)
have=$(docker image inspect -f '{{index .Config.Labels "org.facefind.standin.hash"}}' "$TAG" 2>/dev/null || true)
if [[ "$have" == "$hash" ]]; then
    echo "standin-python: $TAG is cached (hash $hash)" >&2
    echo "$TAG"
    exit 0
fi

echo "standin-python: building $TAG (hash $hash), about 2-3 minutes" >&2
start=$(date +%s)
rootfs="$work/rootfs"
debootstrap --variant=minbase \
    --include=python3,python3-pip,python3-venv,python-is-python3,ca-certificates \
    bookworm "$rootfs" "$MIRROR" > "$work/debootstrap.log" 2>&1 || { tail -20 "$work/debootstrap.log" >&2; exit 1; }
# The machine's CA bundle (its TLS proxy's root included), so pip inside reaches PyPI as pip here does.
ca=$("$HOST_PY" -c 'import ssl; print(ssl.get_default_verify_paths().openssl_cafile)')
cp -L "$ca" "$rootfs/etc/ssl/certs/ca-certificates.crt"
# The official image has no PEP 668 marker: pip installs system-wide there, so it must here too.
rm -f "$rootfs"/usr/lib/python3*/EXTERNALLY-MANAGED
cp -r "$work/wheels" "$rootfs/tmp/wheels"
env -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    chroot "$rootfs" pip install -q --root-user-action=ignore --no-index --find-links /tmp/wheels "$TORCH" >&2
rm -rf "$rootfs/tmp/wheels" "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
tar -C "$rootfs" -c . | docker import \
    --change 'CMD ["python3"]' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'LABEL org.facefind.standin="true"' \
    --change 'LABEL org.facefind.standin.for="python:3.11-slim"' \
    --change 'LABEL org.facefind.standin.hash="'"$hash"'"' \
    --change 'LABEL org.opencontainers.image.description="STAND-IN for python:3.11-slim: Debian bookworm minbase + python3 + CPU torch, built by facefind docker/standin-python.sh; not the official image"' \
    - "$TAG" > /dev/null
echo "standin-python: built $TAG in $(( $(date +%s) - start )) s" >&2
echo "$TAG"
