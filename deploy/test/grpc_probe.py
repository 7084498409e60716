"""Asks a learner what Kubernetes' native gRPC probe asks (deploy/k8s/base): the standard
grpc.health.v1.Health/Check for one service name, in plaintext and without metadata
(the kubelet can send neither a token nor TLS), and checks that the learner's own RPCs
still refuse a caller without the token.

    python deploy/test/grpc_probe.py HEALTH_HOST:PORT SERVICE [LEARNER_HOST:PORT CA_PEM NAME]

The health check goes to HEALTH_HOST:PORT in plaintext. The learner's RPCs are tried
there too, or, given LEARNER_HOST:PORT, over TLS checked against CA_PEM for the
certificate name NAME (the learner's own port, when health has a port of its own).

Uses grpcio only (the messages are one field each, encoded here), so it is independent
of the learner's Rust gRPC stack. Exits non-zero with the reason.
"""

import sys

import grpc

SERVING = 1


def check_request(service: str) -> bytes:
    # HealthCheckRequest { string service = 1; }
    name = service.encode()
    assert len(name) < 128
    return b"\x0a" + bytes([len(name)]) + name if name else b""


def status_of(reply: bytes) -> int:
    # HealthCheckResponse { ServingStatus status = 1; } (an absent field is 0: UNKNOWN)
    if not reply:
        return 0
    if reply[0] != 0x08:
        raise ValueError(f"unexpected reply bytes {reply!r}")
    return reply[1]


def main():
    target, service = sys.argv[1], sys.argv[2]
    learner = sys.argv[3:6]
    with grpc.insecure_channel(target) as ch:
        grpc.channel_ready_future(ch).result(timeout=20)
        check = ch.unary_unary("/grpc.health.v1.Health/Check")
        try:
            reply = check(check_request(service), timeout=5)
        except grpc.RpcError as e:
            print(f"grpc_probe: FAIL: Health/Check({service!r}) without metadata: "
                  f"{e.code().name}: {e.details()}", file=sys.stderr)
            sys.exit(1)
        st = status_of(reply)
        if st != SERVING:
            print(f"grpc_probe: FAIL: Health/Check({service!r}) status {st}, want SERVING", file=sys.stderr)
            sys.exit(1)
        print(f"grpc_probe: Health/Check({service!r}) without token: SERVING")
    if learner:
        addr, ca, name = learner
        creds = grpc.ssl_channel_credentials(root_certificates=open(ca, "rb").read())
        opts = [("grpc.ssl_target_name_override", name)]
        ch = grpc.secure_channel(addr, creds, options=opts)
    else:
        ch = grpc.insecure_channel(target)
    with ch:
        # The learner's RPCs stay behind the token: Register with no metadata is refused.
        register = ch.unary_unary("/iqrl.v1.Learner/Register")
        try:
            register(b"", timeout=5)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAUTHENTICATED:
                print(f"grpc_probe: FAIL: Register without token gave {e.code().name}, want UNAUTHENTICATED",
                      file=sys.stderr)
                sys.exit(1)
            print("grpc_probe: Register without token: UNAUTHENTICATED")
        else:
            print("grpc_probe: FAIL: Register without token was accepted", file=sys.stderr)
            sys.exit(1)


if __name__ == "__main__":
    main()
