"""The comparison study: algorithms x layouts x seeds in parallel processes, then the thesis's figures,
seed-level statistics and a report (report.md / report.html in the study folder). Rerun to resume.

    python recipes/compare.py [key=value ...]      # --help lists every key
    python recipes/compare.py algorithms=[q,dqn,ppo] layouts=[simple] seeds=3 total_frames=50000 workers=2
    python recipes/compare.py overrides=[num_envs=16,ppo.epochs=4] out=runs/study16
    python recipes/compare.py report_only=true out=runs/study
    python recipes/compare.py backend=ray [address=auto|ray://HOST:PORT] [cpus_per_run=1] [max_retries=2]  # scale.md
"""

import sys

from guidedog.analysis.study import StudyConfig, run_study
from guidedog.config import parse_cli
from guidedog.errors import one_line_errors

defaults = StudyConfig(
    algorithms=["q", "dqn", "ppo"],
    layouts=["simple", "dynamic"],
    seeds=5,
    total_frames=0,  # each algorithm's default budget, what its recipe trains
    workers=2,
    out="runs/study",
)

if __name__ == "__main__":
    with one_line_errors():  # a bad grid, key or value (StudyError, ConfigError: ValueErrors) is one line, no traceback
        run_study(parse_cli(defaults, sys.argv[1:]), argv=sys.argv[1:])
