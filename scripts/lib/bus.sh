# Shared by scripts/can-runner and scripts/test (sourced, bash).
# Decides where the bus tests (tests/bus.rs) run: natively on a host whose
# kernel has SocketCAN and vcan0/vcan1, or in a qemu VM (scripts/vm-run).

DSMC_SCRIPTS=${DSMC_SCRIPTS:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}

# True when socket(AF_CAN, SOCK_RAW, CAN_RAW) works on this kernel.
host_has_af_can() {
    if command -v python3 >/dev/null 2>&1; then
        python3 -c 'import socket; socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' \
            >/dev/null 2>&1
    else
        [ -d /proc/net/can ]
    fi
}

vcan_ready() {  # vcan_ready IFACE...: all exist and are up
    local d
    for d in "$@"; do
        ip link show dev "$d" 2>/dev/null | grep -q '[<,]UP[,>]' || return 1
    done
}

# Prints "native" or "vm". DSMC_BUS_MODE=native|vm|auto overrides; inside
# the VM (DSMC_IN_VM=1) it is always native. Natively, vcan0/vcan1 are
# created with scripts/vcan-up --echo when we are root and they are missing.
bus_mode() {
    local mode=${DSMC_BUS_MODE:-auto}
    if [ "${DSMC_IN_VM:-}" = 1 ]; then echo native; return; fi
    case "$mode" in
        native|vm) echo "$mode"; return ;;
        auto) ;;
        *) echo "DSMC_BUS_MODE must be auto, native or vm (got '$mode')" >&2; echo vm; return ;;
    esac
    if host_has_af_can; then
        if vcan_ready vcan0 vcan1; then echo native; return; fi
        if [ "$(id -u)" = 0 ] && "$DSMC_SCRIPTS/vcan-up" 2 --echo >&2; then echo native; return; fi
    fi
    echo vm
}
