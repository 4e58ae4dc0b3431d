"""The methods `dorl evaluate`, `dorl train`, `dorl demo` and `dorl experiment` compare: Greedy,
EPOS, DO-RL and MAPPO. `registry.METHODS` names every one with its entry points; each method's
module holds them; `selectors` builds plan selectors by name."""
