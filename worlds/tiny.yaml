image: tiny.pgm
resolution: 0.1
origin: [0.0, 0.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
mode: trinary
description: 'Test world 10x8 m: a corridor and two rooms in one loop'
starts:
- [5.05, 0.95, 0.0]
- [2.05, 5.05, -1.5708]
- [8.05, 6.05, -2.3562]
