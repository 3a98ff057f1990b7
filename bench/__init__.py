# SPDX-License-Identifier: GPL-3.0-or-later
"""Benchmark and peer baselines (developer only; not part of the built extension)."""
