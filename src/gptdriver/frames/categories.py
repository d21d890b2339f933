"""Object categories: the names a Frame accepts and the occupancy class of each.

Sources keep their own names (nuScenes' ``vehicle.car``, highway-env's ``car``); the prompt uses the
part after the last dot, as GPT-Driver does. The occupancy class decides which objects the collision
metrics rasterise: UniAD counts vehicles only, ST-P3/VAD vehicles and pedestrians.
"""

from __future__ import annotations

from enum import Enum


class OccupancyClass(str, Enum):
    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    STATIC = "static"


# What collision checks count: UniAD's metric counts vehicles, ST-P3/VAD's vehicles and pedestrians
# (road users); static objects never. The planner's self-reflection avoids road users.
VEHICLES = frozenset({OccupancyClass.VEHICLE})
ROAD_USERS = frozenset({OccupancyClass.VEHICLE, OccupancyClass.PEDESTRIAN})


# Short names (the part after the last dot) -> occupancy class. The vehicle set follows UniAD's
# planning metric: car, truck, construction vehicle, bus, trailer, motorcycle, bicycle.
_SHORT_NAME_CLASS: dict[str, OccupancyClass] = {
    "car": OccupancyClass.VEHICLE,
    "truck": OccupancyClass.VEHICLE,
    "bus": OccupancyClass.VEHICLE,
    "bendy": OccupancyClass.VEHICLE,
    "rigid": OccupancyClass.VEHICLE,
    "trailer": OccupancyClass.VEHICLE,
    "construction": OccupancyClass.VEHICLE,
    "construction_vehicle": OccupancyClass.VEHICLE,
    "motorcycle": OccupancyClass.VEHICLE,
    "bicycle": OccupancyClass.VEHICLE,
    "emergency": OccupancyClass.VEHICLE,
    "ambulance": OccupancyClass.VEHICLE,
    "police": OccupancyClass.VEHICLE,
    "pedestrian": OccupancyClass.PEDESTRIAN,
    "adult": OccupancyClass.PEDESTRIAN,
    "child": OccupancyClass.PEDESTRIAN,
    "construction_worker": OccupancyClass.PEDESTRIAN,
    "police_officer": OccupancyClass.PEDESTRIAN,
    "personal_mobility": OccupancyClass.PEDESTRIAN,
    "stroller": OccupancyClass.PEDESTRIAN,
    "wheelchair": OccupancyClass.PEDESTRIAN,
    "animal": OccupancyClass.STATIC,
    "barrier": OccupancyClass.STATIC,
    "trafficcone": OccupancyClass.STATIC,
    "traffic_cone": OccupancyClass.STATIC,
    "debris": OccupancyClass.STATIC,
    "pushable_pullable": OccupancyClass.STATIC,
    "bicycle_rack": OccupancyClass.STATIC,
}

# nuScenes full names whose last part alone is ambiguous or not descriptive.
_FULL_NAME_CLASS: dict[str, OccupancyClass] = {
    "vehicle.emergency.ambulance": OccupancyClass.VEHICLE,
    "vehicle.emergency.police": OccupancyClass.VEHICLE,
    "human.pedestrian.police_officer": OccupancyClass.PEDESTRIAN,
    "human.pedestrian.construction_worker": OccupancyClass.PEDESTRIAN,
}


def short_name(category: str) -> str:
    """The name the prompt shows: the part after the last dot (``vehicle.car`` -> ``car``)."""
    return category.rsplit(".", 1)[-1]


def is_known(category: str) -> bool:
    return category in _FULL_NAME_CLASS or short_name(category) in _SHORT_NAME_CLASS


def occupancy_class(category: str) -> OccupancyClass:
    """The occupancy class of a category; raises ``KeyError`` for an unknown one."""
    if category in _FULL_NAME_CLASS:
        return _FULL_NAME_CLASS[category]
    if category.startswith("human."):
        return OccupancyClass.PEDESTRIAN
    return _SHORT_NAME_CLASS[short_name(category)]
