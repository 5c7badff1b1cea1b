# Sourced by scripts/run and scripts/test: find Python ≥ 3.11, create .venv, install the package;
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
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".${extras}"
    touch "$stamp"
  fi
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
