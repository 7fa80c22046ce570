"""The browser viewer ``dve view``: a thin client, its web server and its page."""
