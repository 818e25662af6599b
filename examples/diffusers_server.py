"""A sketch of an external video generator for gen2act backed by a real image-to-video
model (a diffusers pipeline on a GPU host), speaking the same Zenoh contract as
`examples/video_server.rs`. It is not run by the tests (no model weights here); the
contract itself is tested against the Rust stand-in.

    pip install eclipse-zenoh diffusers torch pillow
    python examples/diffusers_server.py tcp/COORDINATOR:7447 default i2v

Contract (docs/cluster.md, "External video generator"): a query on g2a/<cluster>/generators/<name> carries one JSON line
{"v":7,"body":{"request","prompt","seed","frames","width","height","fps"}} then the first
frame's PNG bytes. Answer with several replies on the same key: a line
{"v":7,"body":{"Accepted":{"request","generator","frames"}}}, then per frame a line
{"v":7,"body":{"Frame":{"request","index"}}} followed by that frame's PNG bytes; or one
{"v":7,"body":{"Refused":{"request","reason"}}}. "v" is gen2act's wire version
(protocol::msg::WIRE_VERSION; tests/cli.rs checks that this file says the current one).
"""
import io
import json
import sys

import zenoh
from PIL import Image


def load_pipeline():
    import torch
    from diffusers import I2VGenXLPipeline  # an image+text-to-video pipeline, never fine-tuned

    pipe = I2VGenXLPipeline.from_pretrained("ali-vilab/i2vgen-xl", torch_dtype=torch.float16, variant="fp16")
    return pipe.to("cuda")


def line(body):
    return json.dumps({"v": 7, "body": body}).encode() + b"\n"


def main():
    connect, cluster, name = (sys.argv[1:] + ["tcp/127.0.0.1:7447", "default", "i2v"][len(sys.argv) - 1 :])[:3]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    pipe = load_pipeline()
    session = zenoh.open(conf)
    key = f"g2a/{cluster}/generators/{name}"

    def on_query(query):
        payload = bytes(query.payload.to_bytes())
        head, png = payload.split(b"\n", 1)
        req = json.loads(head)["body"]
        try:
            first = Image.open(io.BytesIO(png)).convert("RGB")
            import torch

            frames = pipe(
                prompt=req["prompt"],
                image=first,
                num_frames=req["frames"],
                generator=torch.manual_seed(req["seed"]),
            ).frames[0]
            frames = [f.convert("RGB").resize((req["width"], req["height"])) for f in frames[: req["frames"]]]
        except Exception as e:  # the reason travels back to the worker's error
            query.reply(key, line({"Refused": {"request": req["request"], "reason": str(e)}}))
            return
        query.reply(key, line({"Accepted": {"request": req["request"], "generator": "i2vgen-xl@1", "frames": len(frames)}}))
        for i, f in enumerate(frames):
            buf = io.BytesIO()
            f.save(buf, format="PNG")
            query.reply(key, line({"Frame": {"request": req["request"], "index": i}}) + buf.getvalue())

    session.declare_queryable(key, on_query)
    print(f"serving {key} via {connect}")
    input()


if __name__ == "__main__":
    main()
