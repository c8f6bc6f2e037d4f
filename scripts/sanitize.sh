#!/usr/bin/env bash
# Builds the sanitizer presets and runs the whole CTest suite under each
# (docs/testing.md "Sanitizers" says which tests are left out and why, and
# when this last passed).
#   scripts/sanitize.sh            # asan (address + undefined), then tsan
#   scripts/sanitize.sh tsan       # one of them
# Extra ctest arguments after "--" (e.g. -- -R Server). Exits non-zero if a
# build or any test fails; the summary of each preset is printed at the end.
set -uo pipefail
cd "$(dirname "$0")/.."

presets=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do presets+=("$1"); shift; done
[ "${1:-}" = "--" ] && shift
[ ${#presets[@]} -eq 0 ] && presets=(asan tsan)

# Labels left out under every sanitizer (docs/testing.md gives the reasons):
#   hw, hil: need hardware (they skip anyway);
#   sanitizer-slow: their assertions are bounds on wall time or on a real-time
#     schedule that a 2-20x slower instrumented build cannot keep.
exclude='^(hw|hil|sanitizer-slow)$'
# Under TSan also: aravis (libaravis and GLib are not built with TSan, so
# their threads' synchronisation is invisible to it and reported as races).
exclude_tsan='^(hw|hil|sanitizer-slow|aravis)$'

# Any report fails the test: ASan and TSan exit non-zero, UBSan aborts
# (-fno-sanitize-recover=undefined in the asan preset).
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=1:detect_stack_use_after_return=0}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}
export TSAN_OPTIONS=${TSAN_OPTIONS:-halt_on_error=1:second_deadlock_stack=1:report_signal_unsafe=0}

status=0
summary=()
for preset in "${presets[@]}"; do
  case $preset in
    asan) labels=$exclude ;;
    tsan) labels=$exclude_tsan ;;
    *) echo "sanitize.sh: unknown preset $preset (asan or tsan)" >&2; exit 2 ;;
  esac
  echo "== $preset: build ($(date -u +%FT%TZ))"
  if ! { cmake --preset "$preset" >/dev/null && nice -n 10 cmake --build --preset "$preset"; }; then
    summary+=("$preset: BUILD FAILED")
    status=1
    continue
  fi
  echo "== $preset: ctest -LE '$labels' ($(date -u +%FT%TZ))"
  log=build/$preset/sanitize-ctest.log
  # Instrumented code runs 2-20x slower: CTest's per-test limit is raised
  # accordingly (the tests' own deadlines are not touched).
  nice -n 10 ctest --test-dir "build/$preset" --output-on-failure -j2 --timeout 1500 \
    -LE "$labels" "$@" 2>&1 | tee "$log"
  rc=${PIPESTATUS[0]}
  summary+=("$preset: $(grep -E 'tests passed|tests failed' "$log" | tail -1) (exit $rc)")
  [ "$rc" -ne 0 ] && status=1
done
echo "== sanitize.sh summary ($(date -u +%FT%TZ))"
printf '%s\n' "${summary[@]}"
exit $status
