"""Data shipped with the package: the real UR10 + laser-tracker measurements of ipa-robot-accuracy (MIT
licence, ipa-ur10/LICENSE.md) that the demo, the benchmarks and the tests use."""

from pathlib import Path

IPA_UR10 = Path(__file__).resolve().parent / "ipa-ur10"
SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"
SERIES_D = IPA_UR10 / "series_D_iso_cubes.csv"
