"""The Waymo Open Motion ``Scenario`` protobuf schema, built at import time (no TensorFlow, no
``waymo_open_dataset`` package).

Field names and numbers follow DATA_FORMATS.md section 2.3 (read from Waymo's own descriptors).
The schema is proto2, package ``waymo.open_dataset``, and lives in a private descriptor pool,
so it cannot clash with a real ``waymo_open_dataset`` install. Only what hdgt-jax reads is
declared (e.g. not the lidar / camera fields of Scenario); undeclared fields are skipped by the
parser (Waymo's ``womd_scenario_input.tfrecord`` holds such an unknown field 3).

Exports the message classes ``Scenario``, ``Track``, ``ObjectState``, ``RequiredPrediction``,
``DynamicMapState``, ``TrafficSignalLaneState``, ``MapFeature``, ``MapPoint``, ``LaneCenter``,
``LaneNeighbor``, ``BoundarySegment``, ``RoadLine``, ``RoadEdge``, ``StopSign``, ``Crosswalk``,
``SpeedBump``, ``Driveway``; nested enums are reachable as e.g. ``Track.TYPE_VEHICLE``.
``build_schema`` adds further files of the same package to the same pool (the challenge
submission schema of ``waymo_submission.py``).
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "waymo.open_dataset"
_F = descriptor_pb2.FieldDescriptorProto

_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
}

# message -> [(name, number, label, type, packed)]; a type not in _SCALARS names a message
# (plain name) or an enum ("enum:Outer.Inner"), both within the package.
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_MESSAGES: dict[str, list[tuple]] = {
    "Scenario": [
        ("scenario_id", 5, _OPT, "string"),
        ("timestamps_seconds", 1, _REP, "double"),
        ("current_time_index", 10, _OPT, "int32"),
        ("tracks", 2, _REP, "Track"),
        ("dynamic_map_states", 7, _REP, "DynamicMapState"),
        ("map_features", 8, _REP, "MapFeature"),
        ("sdc_track_index", 6, _OPT, "int32"),
        ("objects_of_interest", 4, _REP, "int32"),
        ("tracks_to_predict", 11, _REP, "RequiredPrediction"),
    ],
    "Track": [
        ("id", 1, _OPT, "int32"),
        ("object_type", 2, _OPT, "enum:Track.ObjectType"),
        ("states", 3, _REP, "ObjectState"),
    ],
    "ObjectState": [
        ("center_x", 2, _OPT, "double"),
        ("center_y", 3, _OPT, "double"),
        ("center_z", 4, _OPT, "double"),
        ("length", 5, _OPT, "float"),
        ("width", 6, _OPT, "float"),
        ("height", 7, _OPT, "float"),
        ("heading", 8, _OPT, "float"),
        ("velocity_x", 9, _OPT, "float"),
        ("velocity_y", 10, _OPT, "float"),
        ("valid", 11, _OPT, "bool"),
    ],
    "RequiredPrediction": [
        ("track_index", 1, _OPT, "int32"),
        ("difficulty", 2, _OPT, "enum:RequiredPrediction.DifficultyLevel"),
    ],
    "DynamicMapState": [("lane_states", 1, _REP, "TrafficSignalLaneState")],
    "TrafficSignalLaneState": [
        ("lane", 1, _OPT, "int64"),
        ("state", 2, _OPT, "enum:TrafficSignalLaneState.State"),
        ("stop_point", 3, _OPT, "MapPoint"),
    ],
    "MapFeature": [
        ("id", 1, _OPT, "int64"),
        # oneof feature_data (index 0), see _ONEOFS
        ("lane", 3, _OPT, "LaneCenter"),
        ("road_line", 4, _OPT, "RoadLine"),
        ("road_edge", 5, _OPT, "RoadEdge"),
        ("stop_sign", 7, _OPT, "StopSign"),
        ("crosswalk", 8, _OPT, "Crosswalk"),
        ("speed_bump", 9, _OPT, "SpeedBump"),
        ("driveway", 10, _OPT, "Driveway"),
    ],
    "MapPoint": [("x", 1, _OPT, "double"), ("y", 2, _OPT, "double"), ("z", 3, _OPT, "double")],
    "LaneCenter": [
        ("speed_limit_mph", 1, _OPT, "double"),
        ("type", 2, _OPT, "enum:LaneCenter.LaneType"),
        ("interpolating", 3, _OPT, "bool"),
        ("polyline", 8, _REP, "MapPoint"),
        ("entry_lanes", 9, _REP, "int64", True),
        ("exit_lanes", 10, _REP, "int64", True),
        ("left_neighbors", 11, _REP, "LaneNeighbor"),
        ("right_neighbors", 12, _REP, "LaneNeighbor"),
        ("left_boundaries", 13, _REP, "BoundarySegment"),
        ("right_boundaries", 14, _REP, "BoundarySegment"),
    ],
    "LaneNeighbor": [
        ("feature_id", 1, _OPT, "int64"),
        ("self_start_index", 2, _OPT, "int32"),
        ("self_end_index", 3, _OPT, "int32"),
        ("neighbor_start_index", 4, _OPT, "int32"),
        ("neighbor_end_index", 5, _OPT, "int32"),
        ("boundaries", 6, _REP, "BoundarySegment"),
    ],
    "BoundarySegment": [
        ("lane_start_index", 1, _OPT, "int32"),
        ("lane_end_index", 2, _OPT, "int32"),
        ("boundary_feature_id", 3, _OPT, "int64"),
        ("boundary_type", 4, _OPT, "enum:RoadLine.RoadLineType"),
    ],
    "RoadLine": [
        ("type", 1, _OPT, "enum:RoadLine.RoadLineType"),
        ("polyline", 2, _REP, "MapPoint"),
    ],
    "RoadEdge": [
        ("type", 1, _OPT, "enum:RoadEdge.RoadEdgeType"),
        ("polyline", 2, _REP, "MapPoint"),
    ],
    "StopSign": [("lane", 1, _REP, "int64"), ("position", 2, _OPT, "MapPoint")],
    "Crosswalk": [("polygon", 1, _REP, "MapPoint")],
    "SpeedBump": [("polygon", 1, _REP, "MapPoint")],
    "Driveway": [("polygon", 1, _REP, "MapPoint")],
}

# message -> (oneof name, its fields)
_ONEOFS = {
    "MapFeature": (
        "feature_data",
        {"lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump", "driveway"},
    )
}

# (message, enum name) -> [(value name, number)]
_ENUMS: dict[tuple[str, str], list[tuple[str, int]]] = {
    ("Track", "ObjectType"): [
        ("TYPE_UNSET", 0),
        ("TYPE_VEHICLE", 1),
        ("TYPE_PEDESTRIAN", 2),
        ("TYPE_CYCLIST", 3),
        ("TYPE_OTHER", 4),
    ],
    ("RequiredPrediction", "DifficultyLevel"): [("NONE", 0), ("LEVEL_1", 1), ("LEVEL_2", 2)],
    ("TrafficSignalLaneState", "State"): [
        ("LANE_STATE_UNKNOWN", 0),
        ("LANE_STATE_ARROW_STOP", 1),
        ("LANE_STATE_ARROW_CAUTION", 2),
        ("LANE_STATE_ARROW_GO", 3),
        ("LANE_STATE_STOP", 4),
        ("LANE_STATE_CAUTION", 5),
        ("LANE_STATE_GO", 6),
        ("LANE_STATE_FLASHING_STOP", 7),
        ("LANE_STATE_FLASHING_CAUTION", 8),
    ],
    ("LaneCenter", "LaneType"): [
        ("TYPE_UNDEFINED", 0),
        ("TYPE_FREEWAY", 1),
        ("TYPE_SURFACE_STREET", 2),
        ("TYPE_BIKE_LANE", 3),
    ],
    ("RoadLine", "RoadLineType"): [
        ("TYPE_UNKNOWN", 0),
        ("TYPE_BROKEN_SINGLE_WHITE", 1),
        ("TYPE_SOLID_SINGLE_WHITE", 2),
        ("TYPE_SOLID_DOUBLE_WHITE", 3),
        ("TYPE_BROKEN_SINGLE_YELLOW", 4),
        ("TYPE_BROKEN_DOUBLE_YELLOW", 5),
        ("TYPE_SOLID_SINGLE_YELLOW", 6),
        ("TYPE_SOLID_DOUBLE_YELLOW", 7),
        ("TYPE_PASSING_DOUBLE_YELLOW", 8),
    ],
    ("RoadEdge", "RoadEdgeType"): [
        ("TYPE_UNKNOWN", 0),
        ("TYPE_ROAD_EDGE_BOUNDARY", 1),
        ("TYPE_ROAD_EDGE_MEDIAN", 2),
    ],
}


def build_schema(
    file_name: str,
    messages: dict[str, list[tuple]],
    *,
    oneofs: dict[str, tuple[str, set[str]]] | None = None,
    enums: dict[tuple[str, str], list[tuple[str, int]]] | None = None,
) -> dict[str, type]:
    """Adds one proto2 file of package ``waymo.open_dataset`` to this module's private pool.

    Args:
      file_name: the file's name in the pool (unique).
      messages: message -> [(name, number, label, type[, packed])], as ``_MESSAGES``.
      oneofs: message -> (oneof name, its fields): one oneof per message at most.
      enums: (message, enum name) -> [(value name, number)]: enums nested in a message.

    Returns:
      {message name: its generated class}.
    """
    oneofs, enums = oneofs or {}, enums or {}
    fdp = descriptor_pb2.FileDescriptorProto(name=file_name, package=PACKAGE, syntax="proto2")
    for name, fields in messages.items():
        msg = fdp.message_type.add(name=name)
        for (outer, enum_name), values in enums.items():
            if outer == name:
                enum = msg.enum_type.add(name=enum_name)
                for value_name, number in values:
                    enum.value.add(name=value_name, number=number)
        oneof_name, oneof_fields = oneofs.get(name, ("", set()))
        if oneof_name:
            msg.oneof_decl.add(name=oneof_name)
        for field_name, number, label, type_name, *packed in fields:
            field = msg.field.add(name=field_name, number=number, label=label)
            if type_name in _SCALARS:
                field.type = _SCALARS[type_name]
            elif type_name.startswith("enum:"):
                field.type = _F.TYPE_ENUM
                field.type_name = f".{PACKAGE}.{type_name[5:]}"
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{PACKAGE}.{type_name}"
            if packed and packed[0]:
                field.options.packed = True
            if field_name in oneof_fields:
                field.oneof_index = 0
    _POOL.Add(fdp)
    return {
        name: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name in messages
    }


_POOL = descriptor_pool.DescriptorPool()
_CLASSES = build_schema("hdgt_jax/waymo_scenario.proto", _MESSAGES, oneofs=_ONEOFS, enums=_ENUMS)

Scenario = _CLASSES["Scenario"]
Track = _CLASSES["Track"]
ObjectState = _CLASSES["ObjectState"]
RequiredPrediction = _CLASSES["RequiredPrediction"]
DynamicMapState = _CLASSES["DynamicMapState"]
TrafficSignalLaneState = _CLASSES["TrafficSignalLaneState"]
MapFeature = _CLASSES["MapFeature"]
MapPoint = _CLASSES["MapPoint"]
LaneCenter = _CLASSES["LaneCenter"]
LaneNeighbor = _CLASSES["LaneNeighbor"]
BoundarySegment = _CLASSES["BoundarySegment"]
RoadLine = _CLASSES["RoadLine"]
RoadEdge = _CLASSES["RoadEdge"]
StopSign = _CLASSES["StopSign"]
Crosswalk = _CLASSES["Crosswalk"]
SpeedBump = _CLASSES["SpeedBump"]
Driveway = _CLASSES["Driveway"]
