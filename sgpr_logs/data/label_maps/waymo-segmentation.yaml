# Waymo Open Dataset 3D semantic segmentation (23 classes) -> SG-PR node classes.
# Format: see nuscenes-lidarseg.yaml beside this file.
#
# Choices: traffic lights join traffic-sign; curbs join sidewalk; `walkable` (paths, grass one
# walks on) becomes other-ground. People, two-wheelers, cones, road and lane markers make no node.
name: waymo-segmentation
instances: false
nodes:
  0: drop           # undefined
  1: car            # car
  2: truck          # truck
  3: other-vehicle  # bus
  4: other-vehicle  # other vehicle
  5: drop           # motorcyclist
  6: drop           # bicyclist
  7: drop           # pedestrian
  8: traffic-sign   # sign
  9: traffic-sign   # traffic light
  10: pole          # pole
  11: drop          # construction cone
  12: drop          # bicycle
  13: drop          # motorcycle
  14: building      # building
  15: vegetation    # vegetation
  16: trunk         # tree trunk
  17: sidewalk      # curb
  18: drop          # road (ground only)
  19: drop          # lane marker (ground only)
  20: other-ground  # other ground
  21: other-ground  # walkable
  22: sidewalk      # sidewalk
ground: [17, 18, 19, 20, 21, 22]
