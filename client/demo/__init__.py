"""``dve demo``: the whole system on one machine, from one command."""
