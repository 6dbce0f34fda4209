"""The paper's Tables 1-3 as data (dcsl.tex; D4RL data, the paper's budget): which method
rows and tasks each table has, and the paper's number in each cell, as printed there.
Read by tables.py (the tables on our data) and results.py."""
from __future__ import annotations

from typing import NamedTuple

ANTMAZE = ("antmaze-medium", "antmaze-large")
PICKPLACE = ("pickplace-me", "pickplace-mr", "pickplace-rp")


class Table(NamedTuple):
    title: str
    metric: str                 # "success" (kitchen: subtasks completed of 4) | "timesteps"
    tasks: tuple
    rows: tuple                 # labels of baselines_table.ROWS
    paper: dict                 # task -> label -> the paper's number, as printed there


# Table 1 in % (kitchen's 94.7 and 47.5 read as % of the 4 subtasks), Tables 2 and 3 in
# timesteps to complete.
TABLES = (
    Table("Table 1: success rate", "success", (*ANTMAZE, "kitchen"),
          ("BC", "DCSL-SAC", "SPiRL-SAC", "SkiMo-SAC", "SkiMo-CEM", "DCSL-CEM"),
          {"antmaze-medium": {"BC": "0.0", "DCSL-SAC": "68.0 ± 36.9"},
           "antmaze-large": {"BC": "0.0", "DCSL-SAC": "73.7 ± 5.9"},
           "kitchen": {"BC": "47.5 %", "DCSL-SAC": "94.7 ± 1.5 %"}}),
    Table("Table 2: timesteps to complete", "timesteps", (*ANTMAZE, "kitchen", *PICKPLACE),
          ("SPiRL-SAC", "SkiMo-CEM", "SkiMo-SAC", "DCSL-CEM", "DCSL-SAC"),
          {"antmaze-medium": {"SPiRL-SAC": "988.5 ± 19.8", "SkiMo-CEM": "311.2 ± 95.7",
                              "SkiMo-SAC": "833.7 ± 288.0", "DCSL-CEM": "1000.0 ± 0.0",
                              "DCSL-SAC": "453.6 ± 143.7"},
           "antmaze-large": {"SPiRL-SAC": "990.2 ± 19.5", "SkiMo-CEM": "993.5 ± 13.9",
                             "SkiMo-SAC": "881.5 ± 164.9", "DCSL-CEM": "1000.0 ± 0.0",
                             "DCSL-SAC": "672.2 ± 72.9"},
           "kitchen": {"SPiRL-SAC": "276.6 ± 5.9", "SkiMo-CEM": "205.8 ± 29.0",
                       "SkiMo-SAC": "251.3 ± 23.7", "DCSL-CEM": "262.0 ± 20.1",
                       "DCSL-SAC": "165.1 ± 4.4"},
           "pickplace-me": {"SPiRL-SAC": "87.8 ± 65.0", "SkiMo-CEM": "54.1 ± 21.3",
                            "SkiMo-SAC": "58.0 ± 6.8", "DCSL-CEM": "76.0 ± 15.8",
                            "DCSL-SAC": "80.1 ± 13.7"},
           "pickplace-mr": {"SPiRL-SAC": "138.0 ± 63.2", "SkiMo-CEM": "184.8 ± 24.0",
                            "SkiMo-SAC": "87.3 ± 57.6", "DCSL-CEM": "62.9 ± 5.8",
                            "DCSL-SAC": "56.1 ± 5.1"},
           "pickplace-rp": {"SPiRL-SAC": "130.6 ± 69.4", "SkiMo-CEM": "193.2 ± 13.5",
                            "SkiMo-SAC": "200.0 ± 0.0", "DCSL-CEM": "85.1 ± 22.3",
                            "DCSL-SAC": "64.4 ± 16.3"}}),
    Table("Table 3: timesteps with and without relabeling", "timesteps", PICKPLACE,
          ("DCSL w/o relabel", "DCSL-SAC"),
          {"pickplace-me": {"DCSL w/o relabel": "75.1 ± 16.9", "DCSL-SAC": "80.1 ± 13.7"},
           "pickplace-mr": {"DCSL w/o relabel": "77.8 ± 8.1", "DCSL-SAC": "56.1 ± 5.1"},
           "pickplace-rp": {"DCSL w/o relabel": "98.9 ± 10.8", "DCSL-SAC": "64.4 ± 16.3"}}),
)
