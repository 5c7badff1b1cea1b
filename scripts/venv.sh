# Sourced by scripts/run and scripts/test: find Python ≥ 3.11, create .venv, install the package (and
# build its compiled step);
# install the console's browser libraries; install Debian packages where they are missing.

# apt_install PACKAGE… — as root, or through sudo.
apt_install() {
  local sudo=""
  if [ "$(id -u)" != 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "$* missing and neither root nor sudo is available: apt-get install $*" >&2; exit 1; }
    sudo="sudo"
  fi
  echo "installing Debian's $*"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "$@" >/dev/null
}

ensure_venv() {
  local extras="$1" python=""
  for candidate in python3.11 python3.12 python3.13 python3; do
    if command -v "$candidate" >/dev/null 2>&1 &&
       "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
      python="$candidate"; break
    fi
  done
  [ -n "$python" ] || { echo "Python 3.11 or newer is needed" >&2; exit 1; }
  [ -x .venv/bin/python ] || "$python" -m venv .venv
  local stamp=".venv/.installed${extras}"
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] ||
     [ -n "$(find CMakeLists.txt cpp -newer "$stamp" 2>/dev/null | head -n 1)" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    ensure_build_tools
    # Built in the venv, not in an isolated environment: build/ keeps the compiled step's objects,
    # so a reinstall after a change recompiles only what changed.
    .venv/bin/python -m pip install --quiet --no-build-isolation --config-settings=build-dir='build/{wheel_tag}' \
      -e ".${extras}"
    touch "$stamp"
  fi
}

# What building the compiled step (planner._cycle, CMakeLists.txt) needs: a C/C++ compiler
# (Debian's when there is none), CMake 3.18 or newer (PyPI's when the system's is older or
# missing), and pyproject.toml's build requirements in the venv.
ensure_build_tools() {
  if ! command -v g++ >/dev/null 2>&1 || ! command -v gcc >/dev/null 2>&1; then apt_install g++ gcc; fi
  local version
  version=$(cmake --version 2>/dev/null | head -n 1 | grep -oE '[0-9]+\.[0-9]+' | head -n 1)
  if [ -z "$version" ] || [ "$(printf '%s\n3.18\n' "$version" | sort -V | head -n 1)" != 3.18 ]; then
    .venv/bin/python -m pip install --quiet "cmake>=3.18"
  fi
  local requires
  mapfile -t requires < <(.venv/bin/python -c 'import tomllib
for r in tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"]: print(r)')
  .venv/bin/python -m pip install --quiet "${requires[@]}"
}

# The console's browser libraries, exactly as web/package-lock.json pins them, into
# web/node_modules (the daemon serves them from there); Node and npm from Debian if missing.
ensure_web() {
  local stamp="web/node_modules/.installed"
  if [ -f "$stamp" ] && [ ! web/package-lock.json -nt "$stamp" ]; then return; fi
  command -v npm >/dev/null 2>&1 || apt_install nodejs npm
  (cd web && npm ci --no-audit --no-fund --loglevel=error)
  touch "$stamp"
}
