#!/usr/bin/env bash
# Prepare a fresh Debian machine for pinfactory: Mesa's EGL/GLES (llvmpipe) when missing,
# then a .venv with torch's CPU build first and the project with all its extras.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libEGL.so.1' || need_apt+=(libegl1)
have_lib 'libGLESv2.so.2' || need_apt+=(libgles2)
[ -e /usr/share/glvnd/egl_vendor.d/50_mesa.json ] || need_apt+=(libegl-mesa0)
ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1 || need_apt+=(libgl1-mesa-dri)
command -v fdtoverlay >/dev/null 2>&1 || need_apt+=(device-tree-compiler)
# the real host (Xvfb + Chromium + ChromeDriver) and the NEXUS hub (nats-server)
command -v Xvfb >/dev/null 2>&1 || need_apt+=(xvfb)
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need_apt+=(chromium-driver)
command -v nats-server >/dev/null 2>&1 || need_apt+=(nats-server)
# the files host (docs/fileshost.md): PCManFM, its bubblewrap sandbox, a private session bus,
# and AT-SPI for the teacher (GTK2's atk-bridge module, pyatspi for Debian's Python)
command -v pcmanfm >/dev/null 2>&1 || need_apt+=(pcmanfm)
command -v bwrap >/dev/null 2>&1 || need_apt+=(bubblewrap)
command -v dbus-daemon >/dev/null 2>&1 || need_apt+=(dbus)
[ -x /usr/libexec/at-spi-bus-launcher ] || need_apt+=(at-spi2-core)
ls /usr/lib/*/gtk-2.0/modules/libatk-bridge.so >/dev/null 2>&1 || need_apt+=(libatk-adaptor)
/usr/bin/python3 -c 'import pyatspi' >/dev/null 2>&1 || need_apt+=(python3-pyatspi)
# the kernel tests (tests/kernel): Debian's kernel under QEMU with vivid and dummy_hcd, a static
# busybox for its initramfs, v4l2-ctl to drive vivid and media-ctl for the media pipeline
command -v qemu-system-x86_64 >/dev/null 2>&1 || need_apt+=(qemu-system-x86)
ls /boot/vmlinuz-* >/dev/null 2>&1 || need_apt+=(linux-image-amd64)
[ -x /bin/busybox ] && file -L /bin/busybox 2>/dev/null | grep -q static \
    || need_apt+=(busybox-static)
command -v v4l2-ctl >/dev/null 2>&1 || need_apt+=(v4l-utils)
command -v file >/dev/null 2>&1 || need_apt+=(file)
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)   # the guest's network namespaces
command -v modprobe >/dev/null 2>&1 || need_apt+=(kmod)  # the guest's module dependencies
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "setup: installing ${need_apt[*]} (Mesa EGL/GLES for headless shaders, dtc for" \
         "overlays, Xvfb/Chromium and PCManFM for the real hosts, nats-server for the hub," \
         "QEMU and Debian's kernel for the kernel tests)"
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
# torch's CPU build first: an open range would otherwise pull a multi-GB CUDA build.
.venv/bin/python -c 'import torch' 2>/dev/null || .venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e '.[device,trainer,mujoco,browser,synth,nexus,craft,dev]'
touch .venv/.pinfactory-ready
