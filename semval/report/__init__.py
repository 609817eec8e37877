"""Statistics tables, figures, the HTML report and provenance."""
