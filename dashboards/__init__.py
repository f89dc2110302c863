"""Read MLflow runs by their tags and compare them the way the paper's tables do."""
