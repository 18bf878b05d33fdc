#!/bin/sh
# Installs what `skycell replay --screenshot` needs on a machine without a display: Mesa's
# Vulkan drivers (lavapipe, a CPU rasteriser) for the headless native Rerun viewer.
# Idempotent and quick when already there; needs root (or sudo) and apt-get to install.
set -e
if [ -n "$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null)" ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "viewer-deps: no apt-get; install Mesa's Vulkan drivers (lavapipe) yourself" >&2
    exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "viewer-deps: not root; run: apt-get install mesa-vulkan-drivers" >&2
        exit 0
    fi
fi
# A failed install must not fail `make test`: the screenshot test then skips, saying why.
if ! { $SUDO apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
        mesa-vulkan-drivers libvulkan1 >/dev/null; }; then
    echo "viewer-deps: could not install mesa-vulkan-drivers; replay --screenshot will not work" >&2
fi
exit 0
