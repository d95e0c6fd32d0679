"""The bike's serial protocol: one schema (schema.toml), the host codec, and the firmware header generator.

    from bikectl.protocol import encode, FrameDecoder, SCHEMA
    frame = encode("PARAM_SET", seq=7, param_id=SCHEMA.param("pid_kp").id, value=42.0)
    for msg in FrameDecoder().feed(frame): print(msg.name, msg.fields)

Format and message list: docs/protocol.md."""
from .codec import SCHEMA, Counters, FrameDecoder, Message, ProtocolError, decode, encode, encode_message
from .crc import crc16
from .framing import CobsError, cobs_decode, cobs_encode
from .schema import Schema, SchemaError, load_schema

__all__ = ["SCHEMA", "Counters", "FrameDecoder", "Message", "ProtocolError", "decode", "encode", "encode_message",
           "crc16", "CobsError", "cobs_decode", "cobs_encode", "Schema", "SchemaError", "load_schema"]
