# nuScenes-lidarseg (32 classes, lidarseg/*.bin uint8 per point) -> SG-PR node classes.
#
# Format of a label map (read with yaml.safe_load, every key checked):
#   name:      shown in logs and written with the results
#   nodes:     {raw class id: node class}; a node class is one of car, truck, other-vehicle,
#              sidewalk, other-ground, building, fence, vegetation, trunk, terrain, pole,
#              traffic-sign (or its index 0..11), or `drop`. Ids not listed make no node.
#   ground:    raw ids on the ground surface (used for the ground plane under the sensor)
#   instances: true when the high 16 bits of a label carry an instance id (SemanticKITTI style)
#
# Choices: nuScenes has no separate pole, trunk, traffic-sign or fence classes; static.manmade
# (buildings, walls, poles, signs, ...) becomes building and barriers become fence. People,
# two-wheelers, cones, debris, the ego vehicle and the drivable surface make no node.
name: nuscenes-lidarseg
instances: false
nodes:
  0: drop           # noise
  1: drop           # animal
  2: drop           # human.pedestrian.adult
  3: drop           # human.pedestrian.child
  4: drop           # human.pedestrian.construction_worker
  5: drop           # human.pedestrian.personal_mobility
  6: drop           # human.pedestrian.police_officer
  7: drop           # human.pedestrian.stroller
  8: drop           # human.pedestrian.wheelchair
  9: fence          # movable_object.barrier
  10: drop          # movable_object.debris
  11: drop          # movable_object.pushable_pullable
  12: drop          # movable_object.trafficcone
  13: drop          # static_object.bicycle_rack
  14: drop          # vehicle.bicycle
  15: other-vehicle # vehicle.bus.bendy
  16: other-vehicle # vehicle.bus.rigid
  17: car           # vehicle.car
  18: other-vehicle # vehicle.construction
  19: other-vehicle # vehicle.emergency.ambulance
  20: car           # vehicle.emergency.police
  21: drop          # vehicle.motorcycle
  22: other-vehicle # vehicle.trailer
  23: truck         # vehicle.truck
  24: drop          # flat.driveable_surface (ground only)
  25: other-ground  # flat.other
  26: sidewalk      # flat.sidewalk
  27: terrain       # flat.terrain
  28: building      # static.manmade
  29: drop          # static.other
  30: vegetation    # static.vegetation
  31: drop          # vehicle.ego
ground: [24, 25, 26, 27]
