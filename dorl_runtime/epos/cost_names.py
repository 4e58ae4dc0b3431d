"""The names of EPOS's cost functions (I-EPOS's), importable without numpy: `dorl --help`
lists them; `costs.py` defines each."""

GLOBAL_COSTS = ("rmse", "var", "epos-rmse", "rss", "xcorr", "sqr")
LOCAL_COSTS = ("disc", "index", "pref")
