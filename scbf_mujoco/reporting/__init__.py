"""What a run leaves behind besides metrics.json: figures, tables and videos."""
