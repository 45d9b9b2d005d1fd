"""API keys: creation, hashing, listing and revocation (scopes ``predict`` and ``admin``)."""
