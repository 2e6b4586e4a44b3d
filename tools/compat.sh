#!/usr/bin/env bash
# `make test-compat`: the Blender-facing tests (tests/blender) on other Blender LTS lines.
#   * bpy 4.2.x on Python 3.11            -> ~/.cache/kaustika/venvs/bpy42
#   * bpy 5.2.3 on Python 3.13 (built from Debian's python3.13 source package, as in
#     SPEC.md; cached in ~/.cache/kaustika/python3.13)
#                                          -> ~/.cache/kaustika/venvs/bpy52
# The virtual environments live outside the repository: the extension zip that
# tests/blender/test_package.py builds takes the repository root as its source, and a
# gigabyte of venv inside it would be packed too.
# Each Blender version builds its own copy of the scenes (.blend files are not readable by
# older Blenders) into .cache/compat/<name>/scenes and its own Cycles references.
# Usage: tools/compat.sh [bpy42] [bpy52] [python313]   (default: bpy42 bpy52;
#        python313 only builds the interpreter).  PYTEST_ARGS are passed to pytest.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
CACHE="${KAUSTIKA_CACHE:-$HOME/.cache/kaustika}"
PY313="$CACHE/python3.13"
BPY42="${BPY42_VERSION:-4.2.23}"
BPY52="${BPY52_VERSION:-5.2.3}"
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(bpy42 bpy52)

build_python313() {
    [ -x "$PY313/bin/python3.13" ] && return 0
    echo "compat: building Python 3.13 from Debian's source package into $PY313 (about 4 minutes)"
    local work="$CACHE/python3.13-build" apt="$CACHE/apt"
    mkdir -p "$work" "$apt/lists/partial" "$apt/cache/archives/partial" "$apt/sources"
    # A deb-src entry for trixie with the same URI and keyring as the machine's own list.
    local src uri keyring
    src="$(ls /etc/apt/sources.list.d/*.sources 2>/dev/null | head -1 || true)"
    if [ -n "$src" ]; then
        uri="$(awk '/^URIs:/{print $2; exit}' "$src")"
        keyring="$(awk '/^Signed-By:/{print $2; exit}' "$src")"
    else
        uri="$(awk '/^deb /{print $2; exit}' /etc/apt/sources.list)"
        keyring=""
    fi
    {
        echo "Types: deb-src"
        echo "URIs: $uri"
        echo "Suites: trixie"
        echo "Components: main"
        [ -n "$keyring" ] && echo "Signed-By: $keyring"
    } > "$apt/sources/trixie-src.sources"
    local opts=(-o "Dir::Etc::SourceParts=$apt/sources" -o "Dir::Etc::SourceList=/dev/null"
                -o "Dir::State::Lists=$apt/lists" -o "Dir::Cache=$apt/cache")
    apt-get "${opts[@]}" update -qq
    (cd "$work" && apt-get "${opts[@]}" source --download-only python3.13)
    local orig
    orig="$(ls "$work"/python3.13_*.orig.tar.* | head -1)"
    rm -rf "$work/src" && mkdir -p "$work/src"
    tar -xf "$orig" -C "$work/src" --strip-components=1
    (cd "$work/src" && ./configure --prefix="$PY313" --with-ensurepip=install >/dev/null \
        && make -j2 >/dev/null && make install >/dev/null)
    "$PY313/bin/python3.13" --version
}

compat_requirements() {  # $1 = bpy version -> a requirements file on stdout
    local bpyv="$1"
    grep -vE '^(bpy|numpy|contourpy|matplotlib|scipy)==' requirements.txt | grep -vE '^\s*#|^\s*$'
    echo "bpy==$bpyv"
    case "$bpyv" in
        4.*) echo "numpy==1.26.4"; echo "scipy==1.17.1" ;;  # bpy < 4.5 does not pin numpy<2
        *) echo "scipy" ;;                                  # numpy as bpy requires it
    esac
}

run_target() {  # $1 = name, $2 = python, $3 = bpy version
    # Called in an `||` list, where `set -e` does not apply: every step checks itself.
    local name="$1" py="$2" bpyv="$3"
    local venv="$CACHE/venvs/$name" req="$ROOT/.cache/compat/$name/requirements.txt"
    local scenes="$ROOT/.cache/compat/$name/scenes"
    mkdir -p "$(dirname "$req")" "$scenes" "$CACHE/venvs" || return 1
    compat_requirements "$bpyv" > "$req" || return 1
    tools/setup_venv.sh "$venv" "$py" "$req" || { echo "compat: $name: venv setup failed" >&2; return 1; }
    echo "compat: $name ($("$venv/bin/python" -c 'import bpy; print("bpy", bpy.app.version_string)' 2>/dev/null | tail -1))"
    "$venv/bin/python" scenes/build.py --out "$scenes" || { echo "compat: $name: scenes/build.py failed" >&2; return 1; }
    PYTHONPATH="$ROOT/tools${PYTHONPATH:+:$PYTHONPATH}" \
    KAUSTIKA_SCENES_DIR="$scenes" \
    KAUSTIKA_REFERENCE_CACHE="$ROOT/.cache/compat/$name/references" \
        "$venv/bin/python" -m pytest -p compat_pytest tests/blender -ra ${PYTEST_ARGS:-}
}

status=0
for t in "${targets[@]}"; do
    case "$t" in
        bpy42) run_target bpy42 python3.11 "$BPY42" || status=1 ;;
        bpy52) { build_python313 && run_target bpy52 "$PY313/bin/python3.13" "$BPY52"; } || status=1 ;;
        python313) build_python313 || status=1 ;;
        *) echo "compat: unknown target $t (bpy42, bpy52, python313)" >&2; exit 2 ;;
    esac
done
exit $status
