#!/bin/bash
# Runs a command in a private network namespace with multicast on loopback:
# LCM traffic of the hardware tests never reaches the host's network.
#     unshare --net bash tests/netns.sh CMD...
set -e
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
exec "$@"
