"""Message types for reading bags: rosbags' ROS 2 store, the bag's own definitions, and the
event-camera messages of the field (which neither rosbags nor ROS 2 bags usually carry).

ROS 1 bags and MCAP files embed every definition; ROS 2 sqlite3 bags do not, so types outside
ROS 2 Humble come from :data:`EXTRA` (``event_camera_msgs/EventPacket``, its predecessor
``event_array_msgs/EventArray``, ``dvs_msgs/EventArray``, ``prophesee_event_msgs/EventArray``) or stay
unknown (a clear error naming topic and type). Field order matters (CDR has no field names): these
are the packages' own ``.msg`` files.
"""

from __future__ import annotations

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from mmds.datasets.mcap_writer import DVS_EVENT_ARRAY_MSG, DVS_EVENT_MSG

#: event_camera_msgs/msg/EventPacket.msg; event_array_msgs/msg/EventArray.msg has the same fields in the same
#: order (ros-event-camera's converters rename the type and copy the bytes)
EVENT_PACKET_MSG = ("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
                    "string encoding\nbool is_bigendian\nuint8[] events\n")

EXTRA = {
    "event_camera_msgs/msg/EventPacket": EVENT_PACKET_MSG,
    "event_array_msgs/msg/EventArray": EVENT_PACKET_MSG,
    "dvs_msgs/msg/Event": DVS_EVENT_MSG,  # the definitions mmds' own MCAP writer uses
    "dvs_msgs/msg/EventArray": DVS_EVENT_ARRAY_MSG,
    "prophesee_event_msgs/msg/Event": "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nint16 polarity\n",
    "prophesee_event_msgs/msg/EventArray": "std_msgs/Header header\nuint32 height\nuint32 width\n"
                                           "prophesee_event_msgs/Event[] events\n",
}


def base_typestore():
    """ROS 2 Humble plus :data:`EXTRA` (AnyReader adds what each bag defines itself)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in EXTRA.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts
