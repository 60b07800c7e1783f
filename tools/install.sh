#!/usr/bin/env bash
# Installs wmr-rt for deployment as a systemd service. Build first, as yourself:
#     cargo build --release
# then install, as root:
#     sudo tools/install.sh            # PREFIX=/usr/local by default
# It installs the binaries to $PREFIX/bin (wmr-stack finds its children next to itself), creates
# the system user and group `wmr`, /etc/wmr-rt/default.toml (the embedded default scenario, only if
# absent), the unit templates /etc/systemd/system/wmr-stack@.service (and wmr-monitor@, wmr-bridge@:
# docs/monitor.md, docs/fleet.md), and the README. Then:
#     systemctl enable --now wmr-stack@default
# Re-running it upgrades the binaries and the unit and keeps /etc/wmr-rt as it is. PREFIX,
# UNIT_DIR, CONFIG_DIR and BUILD_DIR (default target/release) can be set in the environment.
set -euo pipefail
cd "$(dirname "$0")/.."

PREFIX=${PREFIX:-/usr/local}
UNIT_DIR=${UNIT_DIR:-/etc/systemd/system}
CONFIG_DIR=${CONFIG_DIR:-/etc/wmr-rt}
BUILD_DIR=${BUILD_DIR:-target/release}
BINARIES=(wmr-stack wmr-plant wmr-controller wmr-logger wmr-fault wmr-bench wmr-report wmr-sim wmr-replay wmr-monitor wmr-bridge wmr-fleet)

if [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo tools/install.sh)" >&2
  exit 1
fi
for binary in "${BINARIES[@]}"; do
  if [ ! -x "$BUILD_DIR/$binary" ]; then
    echo "install.sh: $BUILD_DIR/$binary is missing: run 'cargo build --release' first" >&2
    exit 1
  fi
done

install -d "$PREFIX/bin"
for binary in "${BINARIES[@]}"; do
  install -m 0755 "$BUILD_DIR/$binary" "$PREFIX/bin/$binary"
done

getent group wmr >/dev/null || groupadd --system wmr
getent passwd wmr >/dev/null ||
  useradd --system --gid wmr --home-dir /var/lib/wmr-rt --no-create-home --shell /usr/sbin/nologin wmr

install -d -m 0750 -o root -g wmr "$CONFIG_DIR"
if [ ! -e "$CONFIG_DIR/default.toml" ]; then
  install -m 0640 -o root -g wmr config/paper.toml "$CONFIG_DIR/default.toml"
fi
"$PREFIX/bin/wmr-stack" check --config "$CONFIG_DIR/default.toml"

install -d "$UNIT_DIR"
for unit in wmr-stack@.service wmr-monitor@.service wmr-bridge@.service; do
  sed "s|/usr/local/|$PREFIX/|g" "config/systemd/$unit" >"$UNIT_DIR/$unit"
  chmod 0644 "$UNIT_DIR/$unit"
done

install -d "$PREFIX/share/doc/wmr-rt"
install -m 0644 README.md ARCHITECTURE.md "$PREFIX/share/doc/wmr-rt/"
install -m 0644 config/README.md "$PREFIX/share/doc/wmr-rt/CONFIGURATION.md"
install -d "$PREFIX/share/doc/wmr-rt/docs"
install -m 0644 docs/*.md "$PREFIX/share/doc/wmr-rt/docs/"

if [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  echo "installed; start with: systemctl enable --now wmr-stack@default"
else
  echo "installed; systemd is not running here, so nothing was started"
fi
"$PREFIX/bin/wmr-stack" doctor || true
