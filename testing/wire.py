"""A MAVLink 2 wire without sockets: encodes as one system, decodes as its peer, so every message a
sans-IO state machine gets carries a real header (source sysid/compid, seq, CRC)."""

from mission_io.link import new_codec, parse_datagram


class Wire:
    """Encodes on one side and decodes on the other, so every message carries a real header."""

    def __init__(self, sysid, compid, peer_sysid, peer_compid):
        self.tx = new_codec(sysid, compid)
        self.rx = new_codec(peer_sysid, peer_compid)

    def __call__(self, msgs):
        out = []
        for msg in msgs:
            raw = msg.pack(self.tx)
            self.tx.seq = (self.tx.seq + 1) % 256
            got, bad = parse_datagram(self.rx, raw)
            assert bad == 0
            out.extend(got)
        return out
