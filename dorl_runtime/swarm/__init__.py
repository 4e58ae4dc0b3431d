"""Running a whole swarm on one machine: a router, N agent processes, fault plans, measurements.

`orchestrator` starts and stops everything (`dorl swarm up`); `faults` reads seeded fault plans;
`netns` puts agents on their own network namespaces when a plan cuts, slows or drops links;
`wirebytes` reads what really crossed the network; `procs` owns every child process.
"""
