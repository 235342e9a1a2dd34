"""The MAP-Elites container as a library: tessellations, insert, select, metrics, journal."""
