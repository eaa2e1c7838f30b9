"""Regenerate tests/data/campaign_small.csv: a small simulated campaign (UR10, 8 targets x 17 poses).

Run from the repository root: `.venv/bin/python tests/data/make_campaign_small.py`. The data come from
calib.synthetic (hidden kinematic errors, gravity compliance, 25 um tracker noise), written through the
same writer `localcal import` uses, so the file is a campaign CSV exactly as a user would supply it.
"""

from __future__ import annotations

from pathlib import Path

from calib.kinematics import RobotModel
from calib.synthetic import make_campaign
from collector.formats.campaign_csv import write_campaign_csv

OUT = Path(__file__).parent / "campaign_small.csv"
N_TARGETS, N_FIDUCIALS, SEED = 8, 16, 7


def main() -> None:
    campaign = make_campaign(RobotModel.load("ur10"), n_targets=N_TARGETS, n_fiducials=N_FIDUCIALS, seed=SEED)
    write_campaign_csv(campaign.poses, OUT)
    print(f"wrote {OUT} ({len(campaign.poses)} poses)")


if __name__ == "__main__":
    main()
