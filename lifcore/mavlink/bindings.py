"""The generated LIF dialect module, and MAVLink 2 link objects for it.

    mav = new_mavlink(srcsystem=1, srccomponent=191)   # one object per link
    frame = mav.lif_boxes_3d_encode(...).pack(mav)      # always a MAVLink 2 frame
    msgs = new_mavlink(255, 190).parse_buffer(frame)

No process-wide state: pymavlink's ``mavutil`` switches every link of the process to
MAVLink 2 by setting ``os.environ['MAVLINK20']`` when a v2 byte arrives; here the
bindings are generated for wire protocol 2.0 and each link owns its own ``MAVLink``
object (sequence numbers, signing state, parse buffer), so two links never share
state. Signing is set up per object (see :mod:`lifcore.mavlink.secure_link`).
"""

from __future__ import annotations

import functools
from types import ModuleType
from typing import Any, BinaryIO

from lifcore.mavlink.generate import GENERATED_DIR, MODULE_NAME

# component id our nodes use by default: MAV_COMP_ID_ONBOARD_COMPUTER
DEFAULT_COMPONENT_ID = 191


@functools.cache
def mavlink_module() -> ModuleType:
    """The generated dialect module (``MAVLink`` class, message classes, ``MAVLINK_MSG_ID_LIF_*``, CRC extras).

    Imported once (about 0.25 s) on first use.
    """
    try:
        from lifcore.mavlink.generated import lif  # lazy: 0.25 s, and `lif mavlink generate` must run without it
    except ImportError as exc:  # pragma: no cover - only when the committed bindings were deleted
        raise ImportError(f"LIF MAVLink bindings missing in {GENERATED_DIR / (MODULE_NAME + '.py')}: "
                          "run `lif mavlink generate`") from exc
    if float(lif.WIRE_PROTOCOL_VERSION) != 2.0:  # pragma: no cover - guards against a v1.0 regeneration
        raise ImportError(f"{lif.__file__} was generated for wire protocol {lif.WIRE_PROTOCOL_VERSION}; "
                          "the LIF messages need 2.0 (run `lif mavlink generate`)")
    return lif


def new_mavlink(srcsystem: int, srccomponent: int = DEFAULT_COMPONENT_ID, file: BinaryIO | Any | None = None) -> Any:
    """A fresh MAVLink 2 ``MAVLink`` object of the LIF dialect (common.xml included) for one link.

    ``file`` is anything with ``write(bytes)`` used by ``mav.send(msg)``; None when the
    caller only packs (``msg.pack(mav)``) and parses (``mav.parse_buffer(data)``).
    Raises ValueError for a system or component id outside 0..255.
    """
    for name, value in (("srcsystem", srcsystem), ("srccomponent", srccomponent)):
        if not isinstance(value, int) or not 0 <= value <= 255:
            raise ValueError(f"{name} must be an integer in 0..255, got {value!r}")
    mod = mavlink_module()
    mav = mod.MAVLink(file, srcSystem=srcsystem, srcComponent=srccomponent, use_native=False)
    # MAVLink 2 framing is this object's own setting, not an environment switch
    mav.protocol_marker = mod.PROTOCOL_MARKER_V2
    return mav


def crc_extra(msg_id: int) -> int:
    """CRC_EXTRA of message ``msg_id`` in our dialect; KeyError for an unknown id."""
    return int(mavlink_module().mavlink_map[msg_id].crc_extra)
