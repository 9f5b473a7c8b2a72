# The CAN transport contract suite on a real SocketCAN interface (vcan0): the sandbox the
# project is developed in has no SocketCAN, so these tests run here.
name: vcan

on:
  push:
    paths: ["drivers/**", "tests/drivers/**", "scripts/setup-vcan.sh", ".github/workflows/vcan.yml", "pyproject.toml"]
  pull_request:
    paths: ["drivers/**", "tests/drivers/**", "scripts/setup-vcan.sh", ".github/workflows/vcan.yml", "pyproject.toml"]
  workflow_dispatch:

jobs:
  vcan:
    runs-on: ubuntu-latest
    timeout-minutes: 20
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip
      - name: Load the vcan kernel module
        run: |
          if ! sudo modprobe vcan; then
            sudo apt-get update
            sudo apt-get install -y "linux-modules-extra-$(uname -r)"
            sudo modprobe vcan
          fi
      - name: Create vcan0
        run: sudo scripts/setup-vcan.sh vcan0
      - name: Install
        run: pip install -e ".[dev]"
      - name: SocketCAN contract tests (marker vcan); none may be skipped here
        run: |
          set -o pipefail
          pytest -m vcan -rs tests/drivers/test_transport_contract.py | tee vcan.txt
          if grep -q "SKIPPED" vcan.txt; then echo "vcan tests were skipped on a host with vcan0"; exit 1; fi
      - name: The driver suite on virtual and socketcan
        # udp_multicast needs IPv6 multicast on the host's default interface, which hosted
        # runners may not offer; it runs in the development environment.
        run: pytest -rs tests/drivers -k "not udp"
