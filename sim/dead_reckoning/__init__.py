"""DIS dead reckoning (IEEE 1278.1 Annex E): the models, the sender's decision and the
receiver's table."""
