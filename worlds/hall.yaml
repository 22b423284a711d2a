image: hall.pgm
resolution: 0.1
origin: [0.0, 0.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
mode: trinary
description: 'Env. 3 (Fig. 10): 28x22 m hall, pillars, furniture, alcoves'
starts:
- [24.75, 10.25, 3.1359]
- [3.65, 6.05, -1.9839]
- [13.85, 19.05, -2.3166]
- [14.35, 6.85, -0.1221]
- [1.35, 16.65, -3.1167]
- [21.25, 3.35, 1.8179]
- [21.65, 17.65, -2.6692]
