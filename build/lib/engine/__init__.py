"""engine: the run engine. What one run is (scenarios and their parameter
files), how it runs (the closed loop of plant, drive link and sampled
controller), what it leaves (MCAP run logs, written by a second process)
and what is measured from those logs (metrics).

Layers, each importing only those before it: plant <- controller <- engine
<- hil <- hvsc (the application: command line and reports).
"""
