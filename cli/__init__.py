"""The click front end of piezo-ident, installed as ``piezo_ident.cli``."""
