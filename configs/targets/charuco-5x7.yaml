# A 5 x 7 square ChArUco board (OpenCV >= 4.6 layout), 40 mm squares, 30 mm markers: 24 inner corners.
kind: charuco
squares_x: 5
squares_y: 7
square_size_m: 0.04
marker_size_m: 0.03
dictionary: DICT_4X4_50
legacy_pattern: false
inverted: false
first_marker_id: 0
margin_m: 0.01
