#!/usr/bin/env bash
# Create the peers' virtual environments of `lmpc bench peers` from the pinned requirement files here.
#
#   bash bench/peers/make_envs.sh [acados] [dompc]      (default: both)
#
# Location: $LMPC_PEERS_DIR (default ~/.cache/lmpc/peers), one venv per tool: <dir>/acados, <dir>/dompc.
# An environment whose stamp matches its requirement file is reused as it is.  acados needs Python >= 3.12
# (the comma-deps-acados wheel is built for it): $LMPC_ACADOS_PYTHON, else the first python3.12/python3.13
# found on PATH or in pyenv's versions folder.  do-mpc uses $LMPC_DOMPC_PYTHON or python3.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="${LMPC_PEERS_DIR:-$HOME/.cache/lmpc/peers}"
tools=("$@")
[ ${#tools[@]} -eq 0 ] && tools=(acados dompc)
mkdir -p "$root"

pick_python() {   # the first interpreter of the list that exists and is >= 3.12
  for p in "$@"; do
    if command -v "$p" >/dev/null 2>&1 && "$p" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then
      command -v "$p"; return 0
    fi
  done
  return 1
}

for tool in "${tools[@]}"; do
  req="$here/requirements-$tool.txt"
  [ -f "$req" ] || { echo "make_envs.sh: unknown tool '$tool' (no $req)" >&2; exit 2; }
  env="$root/$tool"
  stamp="$env/.lmpc-requirements.sha256"
  want="$(sha256sum "$req" | cut -d' ' -f1)"
  if [ -x "$env/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    echo "$tool: reusing $env"; continue
  fi
  if [ "$tool" = acados ]; then
    py="${LMPC_ACADOS_PYTHON:-$(pick_python python3.12 python3.13 python3 \
         "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.1[2-9]*/bin/python3 || true)}"
    [ -n "$py" ] || { echo "make_envs.sh: acados needs Python >= 3.12 (set LMPC_ACADOS_PYTHON)" >&2; exit 3; }
  else
    py="${LMPC_DOMPC_PYTHON:-python3}"
  fi
  echo "$tool: creating $env with $py"
  rm -rf "$env"
  "$py" -m venv "$env"
  nice -n 10 "$env/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
  echo "$want" > "$stamp"
done
