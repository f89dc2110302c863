"""Runs assembled from the floors below: grid files to validated trials (``grid``) and a whole run with
its RSU clients in this process (``in_process``); imports every floor below, never Ray or MLflow.
"""
