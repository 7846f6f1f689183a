"""Benchmark: tau-frame-to-last-setpoint latency and CPU use at 10, 50 and 100 Hz (placeholder)."""

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    return 0
