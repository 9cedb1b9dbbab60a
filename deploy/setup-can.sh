#!/usr/bin/env bash
# setup-can.sh - bring up the CAN interface V-CAS talks on.
#
#   sudo deploy/setup-can.sh [CHANNEL] [--bitrate BPS] [--restart-ms MS]   real CAN (default can0, 500000, 100)
#   sudo deploy/setup-can.sh --vcan [CHANNEL]                                virtual CAN for a bench (default vcan0)
#   deploy/setup-can.sh --dry-run ...                                         print the commands only
#
# Real CAN: ip link set CH down; ip link set CH type can bitrate BPS restart-ms MS; ip link set CH up.
# (restart-ms: the controller recovers from bus-off by itself after MS milliseconds.)
# Everything is checked before the link is touched: the arguments, and that an existing CH is of
# the kind asked for (a vcan without --vcan, a CAN controller with --vcan, or a non-CAN interface
# is a usage error, and the link stays as it was).
# Exit status: 0 done, 1 a command failed, 2 usage error.
# SETUP_CAN_SYSFS_NET (default /sys/class/net) is read only; the tests point it at a fake tree.
set -euo pipefail

PROG=${0##*/}
channel=""
bitrate=500000
restart_ms=100
vcan=0
dry_run=0

usage() {
    cat <<USAGE
Usage: $PROG [CHANNEL] [--bitrate BPS] [--restart-ms MS] [--dry-run]
       $PROG --vcan [CHANNEL] [--dry-run]

Bring up a SocketCAN interface for V-CAS.
  CHANNEL          interface name (default: can0, or vcan0 with --vcan)
  --bitrate BPS    CAN bit rate in bit/s (default: 500000, the DBC's Baudrate)
  --restart-ms MS  automatic bus-off recovery delay (default: 100; 0 = off)
  --vcan           create and bring up a virtual CAN interface (bench / HIL)
  --dry-run        print the commands instead of running them (no root needed)
  -h, --help       this text
USAGE
}

die() {
    echo "$PROG: error: $*" >&2
    exit 1
}

usage_error() {
    echo "$PROG: error: $*" >&2
    echo "Try '$PROG --help'." >&2
    exit 2
}

run() {
    if ((dry_run)); then
        echo "$*"
    else
        "$@" || die "'$*' failed"
    fi
}

while (($#)); do
    case "$1" in
        -h | --help) usage; exit 0 ;;
        --vcan) vcan=1 ;;
        --dry-run) dry_run=1 ;;
        --bitrate)
            (($# >= 2)) || usage_error "--bitrate needs a value"
            bitrate=$2; shift ;;
        --bitrate=*) bitrate=${1#*=} ;;
        --restart-ms)
            (($# >= 2)) || usage_error "--restart-ms needs a value"
            restart_ms=$2; shift ;;
        --restart-ms=*) restart_ms=${1#*=} ;;
        -*) usage_error "unknown option '$1'" ;;
        *)
            [[ -z $channel ]] || usage_error "only one CHANNEL, got '$channel' and '$1'"
            channel=$1 ;;
    esac
    shift
done

if [[ -z $channel ]]; then
    if ((vcan)); then channel=vcan0; else channel=can0; fi
fi
[[ $channel =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || usage_error "invalid interface name '$channel'"
if ! [[ $bitrate =~ ^[0-9]{1,7}$ ]] || ((10#$bitrate < 10000 || 10#$bitrate > 8000000)); then
    usage_error "--bitrate must be an integer in 10000..8000000, got '$bitrate'"
fi
bitrate=$((10#$bitrate))
[[ $restart_ms =~ ^[0-9]+$ ]] || usage_error "--restart-ms must be a non-negative integer, got '$restart_ms'"

SYSFS_NET=${SETUP_CAN_SYSFS_NET:-/sys/class/net}
exists() { [[ -e $SYSFS_NET/$channel ]]; }

# kind of an existing interface: vcan, can (a controller), or other (not CAN at all)
link_kind() {
    local type kind
    type=$(cat "$SYSFS_NET/$channel/type" 2>/dev/null || echo "?")
    [[ $type == 280 ]] || { echo other; return; }  # ARPHRD_CAN
    kind=$(ip -details -json link show dev "$channel" 2>/dev/null |
        grep -o '"info_kind": *"[^"]*"' | head -1 | sed 's/.*"\([^"]*\)"$/\1/') || true
    if [[ $kind == vcan || $kind == vxcan ]]; then echo vcan; else echo can; fi
}

if ((!dry_run)); then
    command -v ip >/dev/null || die "'ip' not found (install iproute2)"
    if exists; then
        kind=$(link_kind)
        if ((vcan)) && [[ $kind != vcan ]]; then
            usage_error "$channel exists and is not a virtual CAN interface ($kind): drop --vcan"
        elif ((!vcan)) && [[ $kind == vcan ]]; then
            usage_error "$channel is a virtual CAN interface: use --vcan $channel"
        elif ((!vcan)) && [[ $kind == other ]]; then
            usage_error "$channel is not a CAN interface ('ip link show $channel')"
        fi
    fi
    ((EUID == 0)) || die "must run as root (sudo $0 ...)"
fi

if ((vcan)); then
    if ((dry_run)); then
        echo "modprobe vcan"
        echo "ip link add dev $channel type vcan"
    else
        modprobe vcan 2>/dev/null || true  # may be built in
        if ! exists; then
            run ip link add dev "$channel" type vcan
        fi
    fi
    run ip link set "$channel" up
else
    if ((!dry_run)); then
        modprobe can_raw 2>/dev/null || true
        if ! exists; then
            modprobe mttcan 2>/dev/null || true  # the Orin's on-chip CAN controller
        fi
        exists || die "$channel does not exist (on-chip CAN: check the mttcan driver and the CAN pinmux; USB adapter: plug it in; 'ip link' lists interfaces)"
    fi
    # the bit rate can only be changed while the interface is down
    run ip link set "$channel" down
    run ip link set "$channel" type can bitrate "$bitrate" restart-ms "$restart_ms"
    run ip link set "$channel" txqueuelen 1000
    run ip link set "$channel" up
fi

if ((!dry_run)); then
    state=$(cat "$SYSFS_NET/$channel/operstate" 2>/dev/null || echo "?")
    if ((vcan)); then
        echo "$PROG: $channel up (virtual, operstate $state)"
    else
        echo "$PROG: $channel up at $bitrate bit/s, restart-ms $restart_ms (operstate $state)"
    fi
fi
