import sys

from dorl_runtime.cli.main import main

sys.exit(main())
