"""The methods and plan selectors by name: what the command line lists and validates against.

Plain data with no imports, so that `dorl --help` can print it without loading the methods
(the world model, numpy, pydantic: ~0.8 s); `methods/registry.py` attaches each name's entry
points and `methods/selectors.py` builds the selectors.
"""

# name -> description, in the order `dorl evaluate --help` lists them
METHOD_DESCRIPTIONS: dict[str, str] = {
    "greedy": "each drone alone to its best predicted cell (§6.2)",
    "epos": "random directions and destinations, EPOS selection (§6.2)",
    "do-rl": "PPO directions + EPOS plans (§5)",
    "mappo": "PPO per minute on the timeslot world (§6.2)",
}
METHOD_NAMES = tuple(METHOD_DESCRIPTIONS)
LEARNING_METHODS = ("do-rl", "mappo")  # the methods with a trainer and a shipped policy
# the order studies run the methods and list them: DO-RL, the one the others are compared to, first
COMPARED = ("do-rl", "epos", "mappo", "greedy")
# 'auto' is 'epos'; 'sequential-greedy' and 'random' are cheap selectors for tests and quick runs
SELECTOR_NAMES = ("auto", "epos", "sequential-greedy", "random")
