#!/usr/bin/env bash
# drivelog's set-up-and-run script: everything a fresh clone needs, from the project's own files.
#
#   bash dev.sh demo     # install, then run `drivelog demo` on embedded defaults (no Kafka)
#   bash dev.sh test     # install (with dev extras), start a local Kafka broker, run the tests and the
#                        # benchmarks' --quick mode, stop the broker
#   bash dev.sh install  # install only
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3}
VENV=${DRIVELOG_VENV:-.venv}  # .ci/run keeps one between clean clones (see there)

need_python() {
  "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || {
    echo "dev.sh: Python 3.11+ is required (set PYTHON=/path/to/python3.11)" >&2; exit 2; }
}

need_cxx() {  # builds ingest/_sumostep.cpp and ingest/_capture.cpp (libsumo's step and state capture in C++, GIL
             # released; setup.py); optional: without them drivelog uses libsumo's Python API, same bytes, slower
  command -v c++ >/dev/null && return
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q g++
  else
    echo "dev.sh: no C++ compiler: SUMO state is read through libsumo's Python API (install g++ for full speed)" >&2
  fi
}

install() {
  need_python
  need_cxx
  [ -x "$VENV/bin/python" ] || { mkdir -p "$(dirname "$VENV")"; "$PYTHON" -m venv "$VENV"; }
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
}

need_java() {  # Kafka runs from Maven Central jars on Java 17
  if ! command -v java >/dev/null || ! command -v mvn >/dev/null; then
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
      apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q openjdk-17-jre-headless maven
    else
      echo "dev.sh: Kafka tests need java 17 and mvn on PATH" >&2; exit 2
    fi
  fi
}

type_check() {
  # mypy over the package as it imports (drivelog.store, drivelog.train, ...): the four folders are mapped into
  # drivelog/ at install time, which mypy cannot follow, so it checks a tree of links that has that shape;
  # without it every cross-package import would be Any and go unchecked.
  local tree root mypy rc=0
  root=$(pwd)
  mypy=$(cd "$VENV/bin" && pwd)/mypy
  tree=$(mktemp -d "${TMPDIR:-/tmp}/drivelog-mypy.XXXXXX")
  mkdir "$tree/drivelog"
  for f in drivelog/*; do ln -s "$root/$f" "$tree/drivelog/"; done
  for d in store ingest replay train; do ln -s "$root/$d" "$tree/drivelog/$d"; done
  (cd "$tree" && "$mypy" --config-file "$root/pyproject.toml" --cache-dir "$root/.mypy_cache/package" -p drivelog) || rc=$?
  rm -rf "$tree"
  return $rc
}

run_tests() {
  export RERUN_ANALYTICS=false MPLBACKEND=Agg  # tests switch rerun logging off themselves (conftest)
  "$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true  # no analytics notice or upload from tests
  echo "== lint and types"
  "$VENV/bin/ruff" check .
  type_check
  need_java
  local kdir
  kdir=$(mktemp -d "${TMPDIR:-/tmp}/drivelog-ci-kafka.XXXXXX")
  trap '"$VENV/bin/drivelog" kafka down --data-dir "'"$kdir"'" >/dev/null 2>&1 || true; rm -rf "'"$kdir"'"' EXIT
  "$VENV/bin/drivelog" kafka up --port 19092 --data-dir "$kdir"
  export DRIVELOG_KAFKA=127.0.0.1:19092
  # test files run side by side, one file per worker (its module fixtures built once): the suite waits on
  # SUMO, Kafka and subprocesses more than on a core, and no test may depend on a free one
  "$VENV/bin/python" -m pytest -q -p no:cacheprovider --durations=40 -n auto --maxprocesses 4 --dist loadfile
  for bench in bench/*.py; do
    echo "== $bench --quick"
    "$VENV/bin/python" "$bench" --quick
  done
}

case "${1:-}" in
  install) install ;;
  demo) shift; install; "$VENV/bin/drivelog" demo "$@" ;;
  test) install; run_tests ;;
  *) echo "usage: bash dev.sh demo|test|install" >&2; exit 2 ;;
esac
