#!/usr/bin/env bash
# Make sure Debian's headless-capable chromium is on the machine (the report test drives it
# over the DevTools protocol; tests/test_report.py skips with a reason when it is absent).
# Idempotent: does nothing when /usr/bin/chromium exists.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "warning: chromium not found and cannot be installed here (needs root and apt-get);" \
         "the headless report test will be skipped. Install it with: apt-get install chromium" >&2
    exit 0
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
