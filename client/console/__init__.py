"""``dve client``: the terminal client, its drivers (keyboard, bots), map and log."""
