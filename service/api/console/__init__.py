"""The operator console: a web page over the API (``routes.mount``), its reads (``scene``) and their models."""
