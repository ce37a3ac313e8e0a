#!/bin/sh
# Debian packages the ops tests need (tests/test_ops_*.py): systemd-analyze (unit verification),
# dpkg-deb/dpkg (building and installing the .deb into a scratch root), debugfs/mke2fs (the flashing
# image, edited without root mounts), chronyd -p (the sensors' time config). CI runs as root; call once
# before pytest. Nothing here starts a service (no systemd runs in CI).
set -eu
PACKAGES="systemd dpkg dpkg-dev e2fsprogs chrony"
missing=""
for p in $PACKAGES; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $missing
fi
