"""The wire schema's message classes (edgepose.v1), built at import from the descriptor that tools/gen_proto.sh
generates into `edgepose_descriptor`.

Written by hand rather than by protoc so that one module imports on every protobuf runtime the project meets:
protoc's own Python output runs only on a narrow band of runtimes (code from protoc >= 3.20 needs
`google.protobuf.internal.builder`, absent from Debian 10's python3-protobuf 3.6.1 on the board; code from
protoc < 3.19 is refused by protobuf 4 and newer). Building the classes from the file descriptor uses only the
descriptor pool and message factory, which every version has. Module attributes are the messages
(`Frame2D`, `ConfigAck`, ...), as in a protoc module.
"""
import warnings

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from .edgepose_descriptor import SERIALIZED

FILE_NAME = "edgepose.proto"


def _file_descriptor(pool: descriptor_pool.DescriptorPool):
    """The schema's file in `pool`, added once (a second import or a reload finds it there)."""
    try:
        return pool.FindFileByName(FILE_NAME)
    except KeyError:
        pool.Add(descriptor_pb2.FileDescriptorProto.FromString(SERIALIZED))
        return pool.FindFileByName(FILE_NAME)


def _message_class(pool: descriptor_pool.DescriptorPool, descriptor):
    """The class of a message descriptor: GetMessageClass (protobuf >= 4.21), else the factory of 3.x."""
    get_class = getattr(message_factory, "GetMessageClass", None)
    if get_class is not None:
        return get_class(descriptor)
    return message_factory.MessageFactory(pool).GetPrototype(descriptor)


def parse(message_class, data: bytes):
    """`message_class.FromString(data)`, strict on every runtime: Debian 10's protobuf 3.6.1 (C++) stops at a
    stray end-group tag with only a RuntimeWarning and returns the fields before it, so garbage such as
    b"\\xff\\xff\\xff" would pass as an empty message; here that raises DecodeError like any other bad bytes."""
    message = message_class()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        message.ParseFromString(data)
    if any(issubclass(w.category, RuntimeWarning) for w in caught):
        raise DecodeError("%s: %s" % (message_class.__name__, caught[0].message))
    return message


_POOL = descriptor_pool.Default()
DESCRIPTOR = _file_descriptor(_POOL)
Persons2D = _message_class(_POOL, DESCRIPTOR.message_types_by_name["Persons2D"])
Frame2D = _message_class(_POOL, DESCRIPTOR.message_types_by_name["Frame2D"])
Feedback2D = _message_class(_POOL, DESCRIPTOR.message_types_by_name["Feedback2D"])
CaptureTime = _message_class(_POOL, DESCRIPTOR.message_types_by_name["CaptureTime"])
Skeletons3D = _message_class(_POOL, DESCRIPTOR.message_types_by_name["Skeletons3D"])
SensorHello = _message_class(_POOL, DESCRIPTOR.message_types_by_name["SensorHello"])
ProvisioningStatus = _message_class(_POOL, DESCRIPTOR.message_types_by_name["ProvisioningStatus"])
SensorReceipt = _message_class(_POOL, DESCRIPTOR.message_types_by_name["SensorReceipt"])
BackendReceipts = _message_class(_POOL, DESCRIPTOR.message_types_by_name["BackendReceipts"])
ConfigOffer = _message_class(_POOL, DESCRIPTOR.message_types_by_name["ConfigOffer"])
ConfigAck = _message_class(_POOL, DESCRIPTOR.message_types_by_name["ConfigAck"])
SensorStatus = _message_class(_POOL, DESCRIPTOR.message_types_by_name["SensorStatus"])
MESSAGES = tuple(DESCRIPTOR.message_types_by_name)
