# The board of the caliscope test sessions (shared/data/real/caliscope-charuco-4cam/charuco.toml):
# 4 columns x 5 rows of 54 mm squares, markers 0.75 x square, DICT_4X4_1000, printed inverted on US letter
# paper (the board spans the page width, so no side margin). 12 inner corners.
kind: charuco
squares_x: 4
squares_y: 5
square_size_m: 0.054
marker_size_m: 0.0405
dictionary: DICT_4X4_1000
legacy_pattern: false
inverted: true
first_marker_id: 0
margin_m: 0.0
