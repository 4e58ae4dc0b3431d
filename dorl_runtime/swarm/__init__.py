"""Running a whole swarm on one machine: a router, N agent processes, fault plans, measurements.

`orchestrator.Swarm` brings a swarm up, runs it and stops it (`dorl swarm up`), from its parts:
`processes` starts the router and the agents (through `children`, which owns every child process,
and `netns`/`relay` when agents live on their own network namespaces); `observer` is the
orchestrator's own session (reports in, commands out); `collector` turns one run's reports into
a `report.RunReport`; `fault_injector` applies the run's faults, read from a seeded plan by
`faults`; `wirebytes` reads what really crossed the network. `spec` says what the swarm is;
`synthetic` and `scenario_dataset` write datasets for it.
"""
