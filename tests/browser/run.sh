#!/usr/bin/env bash
# CTest entry of the browser tests: skips (exit 77, CTest SKIP_RETURN_CODE)
# only when Debian's chromium is absent; anything else missing is a failure
# that says what to run.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
chromium="${CHROMIUM:-/usr/bin/chromium}"
if [ ! -x "$chromium" ]; then
  echo "SKIPPED: $chromium is not installed, so the console's browser tests cannot run." \
       "scripts/install-deps.sh installs it (Debian package chromium)." >&2
  exit 77
fi
if ! command -v node >/dev/null 2>&1; then
  echo "FAILED: node is not installed; run scripts/install-deps.sh (Debian packages nodejs npm)." >&2
  exit 1
fi
if [ ! -f "$here/node_modules/playwright-core/package.json" ]; then
  echo "FAILED: $here/node_modules lacks playwright-core; run scripts/install-deps.sh (it runs npm ci there)." >&2
  exit 1
fi
cd "$here"
exec node --test --test-reporter=spec "$here/console.test.mjs"
