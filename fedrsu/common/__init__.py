"""The foundations every floor may import: config tools and ``ConfigError``, weights as numpy dicts
(``params``), stable seeds and RNG state, the torch device and precision, process tuning, CLI error
reporting and the MLflow tracking schema and store check; they import nothing else of fedrsu.
"""
