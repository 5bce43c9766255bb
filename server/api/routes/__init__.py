"""One router per resource: inspections, analyses, station, events, health, ui (status page)."""
