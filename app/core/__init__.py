"""Service core: settings, database, errors, authentication, dependencies and metrics.

Everything here is a factory or a pure definition: importing this package connects to nothing.
"""
