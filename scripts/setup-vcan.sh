#!/usr/bin/env bash
# Create the SocketCAN virtual interface vcan0 for the transport contract suite
# (tests/drivers/test_transport_contract.py, marker `vcan`). Idempotent: running it again
# leaves an existing vcan0 as it is and only makes sure it is up. Needs root (sudo).
#
#   sudo scripts/setup-vcan.sh [IFACE]        # default IFACE=vcan0
#   pytest -m vcan tests/drivers
set -euo pipefail

IFACE="${1:-vcan0}"

if [ "$(id -u)" -ne 0 ]; then
    exec sudo -- "$0" "$@"
fi

if ! modprobe vcan 2>/dev/null; then
    if ! grep -qw vcan /proc/modules 2>/dev/null && [ ! -d /sys/module/vcan ]; then
        echo "setup-vcan: cannot load the vcan module (kernel without CONFIG_CAN_VCAN?)." >&2
        echo "  On Ubuntu: sudo apt-get install linux-modules-extra-\$(uname -r)" >&2
        exit 1
    fi
fi

# The raw and broadcast-manager protocols python-can uses (a periodic send is a BCM task):
# loaded now rather than on first use, when the kernel's module autoload would stall the
# first periodic send (a heartbeat producer started in the middle of an SDO exchange).
modprobe -a can-raw can-bcm 2>/dev/null || true

if ! ip link show dev "$IFACE" >/dev/null 2>&1; then
    ip link add dev "$IFACE" type vcan
fi
# A deeper transmit queue than the default 10 frames: a burst of SDOs at bring-up must not
# overflow it (real CAN adapters: see `ip link set canX txqueuelen`).
ip link set dev "$IFACE" txqueuelen 1000 || true
ip link set up "$IFACE"
ip -details link show dev "$IFACE"
