"""``dve loadtest``: the orchestrator, its bots and workers, faults, figures and report."""
