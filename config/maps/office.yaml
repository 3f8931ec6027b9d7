# An office floor in ROS map_server format (nav2 map_server / map_saver write the same fields).
# 12 x 9 cells of 1 m (20 px at 0.05 m/px); the map frame puts the lower-left corner at (-2, -1).
#   tdsg collect --env pointmaze --map config/maps/office.yaml --out bags/office ...
image: office.pgm
mode: trinary
resolution: 0.05
origin: [-2.0, -1.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
