"""`python -m dorl_runtime.agent --id ... --connect ...`: one agent process, lean.

The same options as `dorl agent`, without importing the rest of the CLI (the scenario
configuration's pydantic and yaml), and with one BLAS thread: an agent's vector work is small,
and many agents share few cores.
"""

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from dorl_runtime.agent.command_line import main  # noqa: E402  (after the BLAS settings: numpy reads them at import)

sys.exit(main())
