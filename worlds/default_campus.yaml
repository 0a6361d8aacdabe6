# The project's default ground-truth world: an outdoor campus, 80 m x 60 m at 0.1 m/cell
# (800 x 600 cells, the grid size of the paper's simulations, Section V-A), fenced at the edge.
# Buildings of several shapes so that the parent robot must go round corners (L-shape inner
# corner, a courtyard reached through a 10 m opening) and subgoal retrieval is needed now and
# then; trees and parked vehicles as small obstacles. Every passage is >= 2 m wide and all free
# space is one region for a 0.3 m robot (test/test_world.py checks both).
# Format: see the docstring of cps_sim/world.py. Units: m, rad.
name: default_campus
description: outdoor campus with an L-shaped hall, a courtyard block, a lab, a round tower,
  a long narrow block, a rotated workshop, a kiosk, trees and parked cars
resolution: 0.1
bounds: [0.0, 0.0, 80.0, 60.0]
default_height_m: 6.0
start: [22.0, 30.0]
fence: true
fence_height_m: 2.0
fence_thickness_m: 0.2
obstacles:
  # -- buildings ------------------------------------------------------------------------------
  - name: l_hall                      # L-shape, inner corner facing south-east
    polygon: [[6.0, 36.0], [24.0, 36.0], [24.0, 42.0], [13.0, 42.0], [13.0, 54.0], [6.0, 54.0]]
    height_m: 12.0
  - name: courtyard_block             # U-shape around a 10 m x 13 m courtyard open to the south
    polygon: [[32.0, 36.0], [37.0, 36.0], [37.0, 49.0], [47.0, 49.0], [47.0, 36.0],
              [52.0, 36.0], [52.0, 54.0], [32.0, 54.0]]
    height_m: 9.0
  - name: lab                         # plain rectangle, the tallest building
    box: [67.0, 46.0, 14.0, 12.0, 0.0]
    height_m: 15.0
  - name: tower                       # round tower
    circle: [16.0, 18.0, 4.5]
    height_m: 15.0
  - name: long_block                  # long narrow block (24 m x 3 m)
    box: [56.0, 26.0, 24.0, 3.0, 0.0]
    height_m: 4.0
  - name: workshop                    # rectangle rotated by 0.3 rad
    box: [36.0, 12.0, 12.0, 7.0, 0.3]
    height_m: 6.0
  - name: kiosk
    box: [70.0, 10.0, 8.0, 6.0, 0.0]
    height_m: 3.5
  # -- small obstacles ------------------------------------------------------------------------
  - name: fountain                    # in the courtyard
    circle: [42.0, 44.0, 1.2]
    height_m: 1.5
  - {name: tree_1, circle: [27.0, 26.0, 0.5], height_m: 6.0}
  - {name: tree_2, circle: [27.0, 31.0, 0.5], height_m: 6.0}
  - {name: tree_3, circle: [40.0, 32.0, 0.5], height_m: 7.0}
  - {name: tree_4, circle: [74.0, 33.0, 0.6], height_m: 8.0}
  - {name: tree_5, circle: [8.0, 28.0, 0.5], height_m: 5.0}
  - {name: tree_6, circle: [58.0, 17.0, 0.6], height_m: 7.0}
  - {name: car_1, box: [56.0, 34.0, 4.5, 1.8, 0.0], height_m: 1.5}
  - {name: van_1, box: [24.0, 8.0, 5.0, 2.0, 1.2], height_m: 2.2}
