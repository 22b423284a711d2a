image: corridors.pgm
resolution: 0.1
origin: [0.0, 0.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
mode: trinary
description: 'Env. 2 (Fig. 9): 45x35 m office floor, corridor grid'
starts:
- [22.75, 1.85, -0.571]
- [43.25, 32.75, -2.3827]
- [1.05, 27.55, -0.3017]
- [20.45, 24.25, 2.2057]
- [2.65, 1.45, -2.0473]
