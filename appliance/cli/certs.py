"""``appliance certs``: a site CA and the certificates of boxes, routers and displays."""
from __future__ import annotations

from appliance.tools.certs import CA_DAYS, LEAF_DAYS, describe, issue, make_ca


def cmd_certs(args) -> int:
    if args.certs_command == "ca":
        print(describe(make_ca(args.dir, args.name, args.days or CA_DAYS, args.force)))
        print(f"keep {args.dir}/ca.key off the network; copy only ca.pem to the boxes and displays")
        return 0
    out = issue(args.dir, args.certs_command, args.name, args.dns or [], args.ip or [],
                args.days or LEAF_DAYS, args.force)
    print(describe(out))
    if args.certs_command == "box":
        print(f"on the box: [zenoh.tls] ca = \"ca.pem\", cert = \"{args.name}.pem\", "
              f"key = \"credential:{args.name}.key\" (LoadCredential={args.name}.key:/etc/easyvis/tls/"
              f"{args.name}.key in a drop-in)")
    return 0


def register(sub) -> None:
    help_ = "make a site CA and certificates for boxes, routers and displays (mutual TLS)"
    p = sub.add_parser("certs", help=help_, description=help_ + (
        ". EC P-256 keys (PKCS#8, mode 0600); every leaf with extendedKeyUsage serverAuth and "
        "clientAuth; its common name is its identity in the access control (zenoh.acl)."))
    csub = p.add_subparsers(dest="certs_command", required=True, metavar="KIND")
    ca = csub.add_parser("ca", help="the site CA: DIR/ca.pem and DIR/ca.key")
    ca.add_argument("--name", default="site-ca", help="the CA's common name (default site-ca)")
    parts = [ca]
    for kind, what in (("box", "an appliance (server to its displays, client of a router)"),
                       ("router", "the operating-room router"),
                       ("display", "a display or operator (its CN goes in zenoh.acl.operators or displays)")):
        k = csub.add_parser(kind, help=f"DIR/NAME.pem and NAME.key for {what}, signed by DIR's CA")
        k.add_argument("name", help="its common name, also the file names (e.g. box0, display-op)")
        k.add_argument("--dns", action="append", metavar="HOST",
                       help="a further host name the others dial (repeatable; a box or router "
                            "always has NAME and localhost)")
        k.add_argument("--ip", action="append", metavar="ADDR",
                       help="an address the others dial, e.g. 192.168.1.20 (repeatable; a box or "
                            "router always has 127.0.0.1)")
        parts.append(k)
    for k in parts:
        k.add_argument("--dir", default="/etc/easyvis/tls",
                       help="where the CA is and the files go (default /etc/easyvis/tls)")
        k.add_argument("--days", type=int, default=None,
                       help=f"valid this many days (default: CA {CA_DAYS}, others {LEAF_DAYS}, "
                            f"never past the CA)")
        k.add_argument("--force", action="store_true", help="overwrite files that exist")
        k.set_defaults(func=cmd_certs)
