"""The load generator's lean HTTP/1.1 client and ``dwam loadtest``'s run, against a real server."""

import argparse
import asyncio
import json

import pytest

from service.loadclient import Client, HTTPError
from service.loadtest import Recorder, add_arguments, main, run_load


def test_run_load_answers_every_route_and_reports_its_figures(server):
    res = asyncio.run(run_load(server.url, "mixed", 2.0, concurrency=3))
    assert set(res["routes"]) == {"plan", "imagine", "surprise"}
    for route, v in res["routes"].items():
        assert v["ok"] > 0 and v["errors"] == {}, (route, v)
        assert 0 < v["p50_ms"] <= v["p99_ms"]
        assert v["server_compute_p50_ms"] > 0  # read from the answers' Server-Timing
    assert res["ok_per_minute"] == []  # no whole minute in two seconds


def test_answers_are_counted_by_the_minute_they_came_back_in():
    rec = Recorder()
    rec.add("plan", 422, 0.1, None)
    rec.add("plan", 200, 0.1, None)
    assert len(rec.answered_at) == 1  # answers only, not refusals
    rec.answered_at = [1.0, 59.9, 61.0, 130.5]  # the last in the part-minute at the end: left out
    assert rec.ok_per_minute(150.0) == [2, 1]
    assert rec.ok_per_minute(30.0) == []


def test_open_loop_and_errors_are_counted_by_status(server):
    bad = {"scene": {"command": "straight"}}  # no ego: a 422 for every request
    res = asyncio.run(run_load(server.url, "plan", 1.0, rate=20, body=bad))
    v = res["routes"]["plan"]
    assert v["ok"] == 0 and v["errors"]["422"] == v["requests"] > 5


def test_client_keeps_its_connection_and_reads_answers_whole(server):
    async def go():
        async with Client(server.url) as c:
            model = (await c.get("/v1/model")).json()
            r = await c.post("/v1/plan", json.dumps({"scene": {"command": "straight"}}).encode())
            assert len(c._idle) == 1  # one connection served both
            return model, r

    model, r = asyncio.run(go())
    assert "config" in model
    assert r.status == 422 and r.headers["content-type"] == "application/json"
    assert "scene.ego" in r.content.decode()


async def _one_off_server(answers: list[bytes]):
    """A raw server on 127.0.0.1 answering each connection's requests with ``answers`` in turn,
    closing the connection after each (as a server whose keep-alive has lapsed)."""
    queue = list(answers)

    async def handle(reader, writer):
        await reader.readuntil(b"\r\n\r\n")
        if queue:
            writer.write(queue.pop(0))
            await writer.drain()
        writer.close()

    srv = await asyncio.start_server(handle, "127.0.0.1", 0)
    return srv, srv.sockets[0].getsockname()[1]


def test_chunked_answers_and_a_connection_the_server_closed():
    chunked = b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n4\r\nwiki\r\n5;x=1\r\npedia\r\n0\r\n\r\n"
    kept = b"HTTP/1.1 201 Created\r\ncontent-length: 2\r\n\r\nok"  # says nothing of closing: kept

    async def go():
        srv, port = await _one_off_server([kept, chunked])
        async with srv, Client(f"http://127.0.0.1:{port}", timeout=5) as c:
            first = await c.get("/")
            second = await c.get("/")  # the kept connection is closed by now: sent again on a new one
            with pytest.raises(HTTPError):  # no answer at all: the server closes at once
                await c.get("/")
        return first, second

    first, second = asyncio.run(go())
    assert (first.status, first.content) == (201, b"ok")
    assert (second.status, second.content) == (200, b"wikipedia")


def test_a_server_that_does_not_answer_times_out():
    async def go():
        async def hang(reader, writer):
            await asyncio.sleep(5)

        srv = await asyncio.start_server(hang, "127.0.0.1", 0)
        async with srv, Client(f"http://127.0.0.1:{srv.sockets[0].getsockname()[1]}", timeout=0.3) as c:
            with pytest.raises(HTTPError, match="no answer within 0.3 s"):
                await c.get("/")

    asyncio.run(go())


def test_only_http_urls():
    with pytest.raises(ValueError, match="http:// or https://"):
        Client("ftp://127.0.0.1:21")


def test_loadtest_refuses_one_body_for_mixed_routes(tmp_path, capsys):
    p = argparse.ArgumentParser()
    add_arguments(p)
    body = tmp_path / "plan.json"
    body.write_text("{}")
    assert asyncio.run(main(p.parse_args(["--route", "mixed", "--body", str(body)]))) == 2
    assert "--body is one route's body" in capsys.readouterr().err
