# Every task in the driver's own process, one after another: no Ray (debugging, small runs, tests).
mode: serial
