"""In-process flights and Monte Carlo campaigns: where plant and controller meet without MAVLink.

The only part of sim_bridge that imports flightctl's controller (tests/test_layering.py keeps it
so): the in-process transport and runner (flightctl's FlightLoop on the simulation), the named
conditions, the ablation variants, the campaigns (spec, flight plan, run, report) and the
paper-style figures.
"""
