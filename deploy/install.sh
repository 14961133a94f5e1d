#!/usr/bin/env bash
# Install the EasyVis appliance on a Debian training-box PC (as root). Safe to run again:
# an upgrade copies the project, refreshes the venv and the unit, and keeps the
# site's config and udev rules if they were edited.
#   deploy/install.sh              install (the service is not started)
#   deploy/install.sh --enable     also enable and start easyvis-appliance.service
#   deploy/install.sh --dry-run    print the steps (as "+ command"), change nothing
# Options: --prefix DIR (default /opt/easyvis), --config FILE (default config/box-v4l2.toml).
# The venv is built from PYTHON (default Debian's /usr/bin/python3), which the service user must
# be able to run.
set -euo pipefail

SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/easyvis
CONFIG="$SRC/config/box-v4l2.toml"
ETC=/etc/easyvis
RULES=/etc/udev/rules.d/99-easyvis.rules
UNIT=/etc/systemd/system/easyvis-appliance.service
USER_NAME=easyvis
DRY=0
ENABLE=0

usage() { sed -n '2,8s/^# \{0,1\}//p' "$0"; }
while (($#)); do
  case "$1" in
    --dry-run) DRY=1 ;;
    --enable) ENABLE=1 ;;
    --prefix) PREFIX=${2:?--prefix needs a directory}; shift ;;
    --config) CONFIG=${2:?--config needs a file}; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
  esac
  shift
done
case "$PREFIX" in /|/usr|/etc|/var|"") echo "install.sh: refusing --prefix $PREFIX" >&2; exit 2 ;; esac

# The venv's bin/python is a link to the interpreter it was made from. One under /root (pyenv,
# conda: root's `python3`) cannot be run by the service user, and the service then fails with
# "Permission denied". Debian's interpreter, unless PYTHON says otherwise; refused if the
# service user could not run it.
PY=${PYTHON:-/usr/bin/python3}
# Can users other than root run $1? The file and every folder above it open to others
# (group access is not counted: the service user is in no group of root's).
others_can_run() {
  local p mode
  p=$(realpath -e "$1" 2>/dev/null) || return 1
  mode=$(stat -c %A "$p"); [[ ${mode:9:1} == [xt] ]] || return 1
  while [[ $p != / ]]; do
    p=$(dirname "$p")
    mode=$(stat -c %A "$p"); [[ ${mode:9:1} == [xt] ]] || return 1
  done
}
refuse_python() {
  echo "install.sh: $1 is $(realpath -m "$1"), which the service user $USER_NAME cannot run" \
       "(a folder on its way or the file is closed to other users); $2" >&2
  exit 1
}
if [[ ! -x "$PY" ]]; then
  echo "install.sh: no Python at $PY: apt-get install python3 python3-venv, or set PYTHON=" >&2
  exit 1
fi
others_can_run "$PY" || refuse_python "$PY" "build the venv from Debian's: PYTHON=/usr/bin/python3 $0"
if [[ -e "$PREFIX/.venv/bin/python" ]] && ! others_can_run "$PREFIX/.venv/bin/python"; then
  refuse_python "$PREFIX/.venv/bin/python" "remove the venv (rm -rf $PREFIX/.venv) and run $0 again"
fi

say() { printf '==> %s\n' "$*"; }
# Run a command, or in a dry run print it quoted so it can be pasted.
run() {
  if ((DRY)); then printf '+'; printf ' %q' "$@"; printf '\n'; else "$@"; fi
}
# Install $1 as $2 unless $2 exists with other content (a site edit): then beside it as $2.dist.
install_keep() {
  local src=$1 dst=$2 mode=$3
  if [[ -e "$dst" ]] && ! cmp -s "$src" "$dst"; then
    say "keeping the edited $dst; the shipped version goes to $dst.dist"
    run install -D -m "$mode" "$src" "$dst.dist"
  else
    run install -D -m "$mode" "$src" "$dst"
  fi
}

if ((!DRY)) && [[ $(id -u) != 0 ]]; then
  echo "install.sh: run as root (sudo deploy/install.sh), or with --dry-run to see the steps" >&2
  exit 1
fi

say "service user and group: $USER_NAME"
getent group video >/dev/null || run groupadd --system video
getent group "$USER_NAME" >/dev/null || run groupadd --system "$USER_NAME"
if id -u "$USER_NAME" >/dev/null 2>&1; then
  id -nG "$USER_NAME" | grep -qw video || run usermod -a -G video "$USER_NAME"
else
  run useradd --system --gid "$USER_NAME" --groups video --home-dir /var/lib/easyvis \
      --no-create-home --shell /usr/sbin/nologin --comment "EasyVis appliance" "$USER_NAME"
fi

say "project: $SRC -> $PREFIX"
if [[ "$(realpath -m "$SRC")" == "$(realpath -m "$PREFIX")" ]]; then
  say "already in $PREFIX, not copying"
else
  run install -d -m 0755 "$PREFIX"
  # The venv is built in place by bootstrap; build outputs and VCS data stay behind.
  excludes=(--exclude=./.venv --exclude=./.venv-* --exclude=./.git --exclude=__pycache__
            --exclude='*.egg-info' --exclude=./runs --exclude=./build --exclude=./out
            --exclude=./.pytest_cache)
  if ((DRY)); then
    printf '+ tar -C %q' "$SRC"; printf ' %q' "${excludes[@]}"
    printf ' -cf - . | tar -C %q --no-same-owner -xf -\n' "$PREFIX"
  else
    tar -C "$SRC" "${excludes[@]}" -cf - . | tar -C "$PREFIX" --no-same-owner -xf -
  fi
  # The service user reads the code; nobody but root writes it.
  run find "$PREFIX" -path "$PREFIX/.venv" -prune -o -exec chmod u+rwX,go+rX,go-w {} +
fi

say "virtual environment: $PREFIX/.venv (from $PY)"
run env PYTHON="$PY" "$PREFIX/deploy/bootstrap.sh"
if ((!DRY)) && ! others_can_run "$PREFIX/.venv/bin/python"; then
  refuse_python "$PREFIX/.venv/bin/python" "remove the venv (rm -rf $PREFIX/.venv) and run $0 again"
fi

say "configuration: $ETC"
run install -d -m 0750 -o root -g "$USER_NAME" "$ETC"
if [[ -e "$ETC/box.toml" ]]; then
  say "keeping $ETC/box.toml"
elif [[ -f "$CONFIG" ]]; then
  run install -m 0640 -o root -g "$USER_NAME" "$CONFIG" "$ETC/box.toml"
else
  say "WARNING: no config at $CONFIG; write $ETC/box.toml before starting the service"
fi

say "udev rules: $RULES"
install_keep "$SRC/udev/99-easyvis.rules" "$RULES" 0644
if command -v udevadm >/dev/null && [[ -S /run/udev/control ]]; then
  run udevadm control --reload
  run udevadm trigger --subsystem-match=video4linux --subsystem-match=usb
else
  say "udev is not running here: the rules apply at the next boot"
fi

say "systemd unit: $UNIT"
if [[ "$PREFIX" == /opt/easyvis ]]; then
  run install -D -m 0644 "$SRC/deploy/easyvis-appliance.service" "$UNIT"
elif ((DRY)); then
  printf "+ sed 's#/opt/easyvis#%s#g' %q > %q\n" "$PREFIX" "$SRC/deploy/easyvis-appliance.service" "$UNIT"
else
  # The unit names /opt/easyvis; another prefix gets a rewritten copy.
  sed "s#/opt/easyvis#$PREFIX#g" "$SRC/deploy/easyvis-appliance.service" > "$UNIT"
  chmod 0644 "$UNIT"
fi
# The operating-room display's gateway: installed, not enabled (a box may have no monitor).
DISPLAY_UNIT=/etc/systemd/system/easyvis-display.service
say "display unit: $DISPLAY_UNIT (enable it with: systemctl enable --now easyvis-display.service)"
if [[ "$PREFIX" == /opt/easyvis ]]; then
  run install -D -m 0644 "$SRC/deploy/easyvis-display.service" "$DISPLAY_UNIT"
elif ((DRY)); then
  printf "+ sed 's#/opt/easyvis#%s#g' %q > %q\n" "$PREFIX" "$SRC/deploy/easyvis-display.service" "$DISPLAY_UNIT"
else
  sed "s#/opt/easyvis#$PREFIX#g" "$SRC/deploy/easyvis-display.service" > "$DISPLAY_UNIT"
  chmod 0644 "$DISPLAY_UNIT"
fi
if [[ -d /run/systemd/system ]]; then
  run systemctl daemon-reload
  if ((ENABLE)); then
    run systemctl enable --now easyvis-appliance.service
  else
    say "start it with: systemctl enable --now easyvis-appliance.service"
  fi
else
  say "systemd is not running here: enable the unit on the box with systemctl enable easyvis-appliance.service"
fi
say "done; check the box with: sudo -u $USER_NAME $PREFIX/.venv/bin/appliance doctor --config $ETC/box.toml"
