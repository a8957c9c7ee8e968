"""The bus's transport extras: credentials, the router's access control, TLS (see auth.py, docs/security.md)."""
