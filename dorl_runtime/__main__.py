from dorl_runtime.cli.main import entry

entry()
