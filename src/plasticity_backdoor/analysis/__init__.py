"""Reading a study store: statistics, rankings and the SCC diagnosis, tables, figures, the report."""
