#!/usr/bin/env bash
# Fuzzes one libFuzzer target (tests/fuzz/, docs/testing.md "Fuzzing").
#   scripts/fuzz.sh TARGET [SECONDS] [extra libFuzzer flags...]
# TARGET: protocol | rig_config | take_json. Builds the "fuzz" preset (clang),
# then fuzzes for SECONDS (default 600) at nice 10 on one core, starting from
# the committed seeds in tests/fuzz/corpus/TARGET/ and the inputs earlier runs
# found (build/fuzz/corpus/TARGET/, never committed). Crashes land in
# build/fuzz/artifacts/TARGET/; the last lines printed are libFuzzer's final
# stats (execs, coverage, corpus size), which docs/testing.md records.
set -euo pipefail
cd "$(dirname "$0")/.."
target=${1:?usage: scripts/fuzz.sh protocol|rig_config|take_json [SECONDS] [libFuzzer flags...]}
seconds=${2:-600}
shift $(( $# >= 2 ? 2 : 1 ))
[ -f "tests/fuzz/${target}_fuzz.cpp" ] || { echo "fuzz.sh: no target $target" >&2; exit 2; }

cmake --preset fuzz >/dev/null
nice -n 10 cmake --build --preset fuzz --target "fuzz_$target"

work=build/fuzz/corpus/$target
artifacts=build/fuzz/artifacts/$target
mkdir -p "$work" "$artifacts"
dict=()
[ -f "tests/fuzz/$target.dict" ] && dict=(-dict="tests/fuzz/$target.dict")
target_flags=()
# The server frees a connection on its own thread after the input has run, so
# every input looks like a leak to libFuzzer's per-input check, which then
# stops the world to scan the heap (a 2x slowdown). Leaks are still reported
# at exit (ASAN_OPTIONS detect_leaks=1).
[ "$target" = protocol ] && target_flags+=(-detect_leaks=0)
export ASAN_OPTIONS=${ASAN_OPTIONS:-abort_on_error=1:detect_leaks=1}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1}
echo "fuzz.sh: $target for ${seconds}s, $(date -u +%FT%TZ), clang $(clang++ -dumpversion)"
exec nice -n 10 "build/fuzz/bin/fuzz_$target" "$work" "tests/fuzz/corpus/$target" \
  -max_total_time="$seconds" -timeout=60 -rss_limit_mb=2048 -print_final_stats=1 \
  -artifact_prefix="$artifacts/" "${dict[@]}" "${target_flags[@]}" "$@"
