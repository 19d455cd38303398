# SPDX-License-Identifier: GPL-3.0-or-later
"""The interactive path in a GUI Blender (under Xvfb): the modal operator, progress, Esc, undo, screenshots.

Run: blender --factory-startup --enable-event-simulate -P gui_modal.py -- ZIP ENGINE_PYTHON OUT_DIR
Writes OUT_DIR/gui_results.json ({"ok": bool, "checks": {...}, "log": [...]}) and screenshots
OUT_DIR/gui_running.png (mid-match), OUT_DIR/gui_done.png (after the second run), grabbed from the X
server with the sidebar on the DiffuMatch tab, then quits Blender. Everything runs from
bpy.app.timers callbacks, so the window's event loop (and the operator's modal timer) runs.
"""
import json
import os
import sys
import time
import traceback

import bpy

ZIP, ENGINE_PY, OUT = (sys.argv[sys.argv.index("--") + 1:] + ["", "", ""])[:3]
os.makedirs(OUT, exist_ok=True)
MODULE = "bl_ext.user_default.diffumatch"
LOG, CHECKS = [], {}
T0 = time.time()


def log(msg):
    LOG.append(f"{time.time() - T0:6.1f}s {msg}")
    print("[gui_modal]", LOG[-1], flush=True)


def check(name, cond, detail=""):
    CHECKS[name] = {"ok": bool(cond), "detail": str(detail)}
    log(f"{'ok  ' if cond else 'FAIL'} {name} {detail}")


def finish():
    ok = bool(CHECKS) and all(c["ok"] for c in CHECKS.values())
    with open(os.path.join(OUT, "gui_results.json"), "w") as fh:
        json.dump({"ok": ok, "checks": CHECKS, "log": LOG}, fh, indent=1)
    import addon_utils

    addon_utils.disable(MODULE, default_set=False)
    bpy.ops.wm.quit_blender()


def view3d():
    win = bpy.context.window_manager.windows[0]
    area = max((a for a in win.screen.areas if a.type == "VIEW_3D"), key=lambda a: a.width * a.height)
    region = next(r for r in area.regions if r.type == "WINDOW")
    return win, area, region


def override():
    win, area, region = view3d()
    return bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region)


def state():
    import importlib

    return importlib.import_module(MODULE + ".operators").State


def x11_grab():
    """The X display's root window as an (h, w, 3) uint8 array, through libX11 (a Blender dependency).

    Blender's own screen.screenshot reads back a black frame under Xvfb; the X server has the real pixels."""
    import ctypes
    import ctypes.util

    import numpy as np

    class XImage(ctypes.Structure):
        _fields_ = [("width", ctypes.c_int), ("height", ctypes.c_int), ("xoffset", ctypes.c_int),
                    ("format", ctypes.c_int), ("data", ctypes.c_void_p), ("byte_order", ctypes.c_int),
                    ("bitmap_unit", ctypes.c_int), ("bitmap_bit_order", ctypes.c_int), ("bitmap_pad", ctypes.c_int),
                    ("depth", ctypes.c_int), ("bytes_per_line", ctypes.c_int), ("bits_per_pixel", ctypes.c_int),
                    ("red_mask", ctypes.c_ulong), ("green_mask", ctypes.c_ulong), ("blue_mask", ctypes.c_ulong)]

    x = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
    x.XOpenDisplay.restype = ctypes.c_void_p
    x.XOpenDisplay.argtypes = [ctypes.c_char_p]
    for fn in ("XDefaultScreen", "XDisplayWidth", "XDisplayHeight", "XCloseDisplay"):
        getattr(x, fn).restype = ctypes.c_int
    x.XDefaultScreen.argtypes = [ctypes.c_void_p]
    x.XDisplayWidth.argtypes = x.XDisplayHeight.argtypes = [ctypes.c_void_p, ctypes.c_int]
    x.XCloseDisplay.argtypes = [ctypes.c_void_p]
    x.XDefaultRootWindow.restype = ctypes.c_ulong
    x.XDefaultRootWindow.argtypes = [ctypes.c_void_p]
    x.XGetImage.restype = ctypes.POINTER(XImage)
    x.XGetImage.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int, ctypes.c_int, ctypes.c_uint,
                            ctypes.c_uint, ctypes.c_ulong, ctypes.c_int]
    x.XDestroyImage.argtypes = [ctypes.POINTER(XImage)]
    dpy = x.XOpenDisplay(None)
    if not dpy:
        raise RuntimeError(f"cannot open X display {os.environ.get('DISPLAY')!r}")
    try:
        scr = x.XDefaultScreen(dpy)
        w, h = x.XDisplayWidth(dpy, scr), x.XDisplayHeight(dpy, scr)
        img = x.XGetImage(dpy, x.XDefaultRootWindow(dpy), 0, 0, w, h, 0xFFFFFFFF, 2)  # AllPlanes, ZPixmap
        if not img:
            raise RuntimeError("XGetImage failed")
        im = img.contents
        if im.bits_per_pixel != 32:
            raise RuntimeError(f"unsupported X image: {im.bits_per_pixel} bits per pixel")
        raw = ctypes.string_at(im.data, im.bytes_per_line * im.height)
        px = np.frombuffer(raw, dtype="<u4" if im.byte_order == 0 else ">u4")
        px = px.reshape(im.height, im.bytes_per_line // 4)[:, :im.width]
        masks = (im.red_mask, im.green_mask, im.blue_mask)
        x.XDestroyImage(img)
    finally:
        x.XCloseDisplay(dpy)
    shifts = [(m & -m).bit_length() - 1 for m in masks]
    return np.stack([((px & m) >> s).astype(np.uint8) for m, s in zip(masks, shifts)], axis=-1)


def write_png(path, rgb):
    import struct
    import zlib

    h, w, _ = rgb.shape
    rows = b"".join(b"\x00" + rgb[i].tobytes() for i in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    with open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                 + chunk(b"IDAT", zlib.compress(rows, 6)) + chunk(b"IEND", b""))


def screenshot(name):
    path = os.path.join(OUT, name)
    with override():
        bpy.ops.wm.redraw_timer(type="DRAW_WIN_SWAP", iterations=1)  # a fresh frame on the display first
    try:
        rgb = x11_grab()
        write_png(path, rgb)
        lit = float((rgb.max(axis=-1) > 16).mean())
        check(f"screenshot_{name}", lit > 0.2, f"{rgb.shape[1]}x{rgb.shape[0]} from X, {lit:.0%} non-black")
    except Exception as exc:  # no X (e.g. a headless run): Blender's own, black under Xvfb
        log(f"X grab failed ({exc}); screen.screenshot instead")
        with override():
            bpy.ops.screen.screenshot(filepath=path)
    log(f"screenshot {path}")


def sidebar_ui():
    win, area, _ = view3d()
    ui = next(r for r in area.regions if r.type == "UI")
    return win, ui, ui.x + ui.width - 8, ui.y + ui.height // 2  # over the tab strip, on no button


def names():
    tgt = bpy.data.objects.get("Tgt")
    return sorted(bpy.data.objects.keys()), [u.name for u in tgt.data.uv_layers] if tgt else []


def setup():
    bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default", enable_on_install=True)
    check("installed", hasattr(bpy.ops.diffumatch, "match_selected") and MODULE in bpy.context.preferences.addons)
    bpy.context.preferences.addons[MODULE].preferences.engine_python = ENGINE_PY
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    objs = []
    for name, loc in (("Src", (-1.6, 0, 0)), ("Tgt", (1.6, 0, 0))):
        bpy.ops.mesh.primitive_monkey_add(location=loc)
        o = bpy.context.active_object
        o.name = name
        mod = o.modifiers.new("Sub", "SUBSURF")
        mod.levels = 2 if name == "Src" else 1  # a few seconds of matching: time to see progress
        with override():
            bpy.ops.object.modifier_apply(modifier="Sub")
        objs.append(o)
    src, tgt = objs
    tgt.rotation_euler = (0, 0, 0.4)
    for o in bpy.context.view_layer.objects:
        o.select_set(o in objs)
    bpy.context.view_layer.objects.active = tgt
    win, area, region = view3d()
    area.spaces[0].show_region_ui = True
    with override():
        bpy.ops.view3d.view_selected()
    bpy.context.scene.diffumatch.mode = "fast"
    bpy.ops.ed.undo_push(message="scene ready")
    return select_tab


TAB = {"tries": 0}


def select_tab():
    """The sidebar on the DiffuMatch tab. Region.active_panel_category is read-only in 4.3, so
    Ctrl+wheel over the sidebar's tab strip (Blender's own tab cycling; over a button that cycles
    values it would go to the button), one simulated event per tick."""
    win, ui, x, y = sidebar_ui()
    if ui.active_panel_category != "DiffuMatch" and TAB["tries"] < 8:
        if TAB["tries"] == 0:  # Esc closes the splash screen, which would take the events
            win.event_simulate(type="ESC", value="PRESS")
            win.event_simulate(type="ESC", value="RELEASE")
            win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
        else:
            win.event_simulate(type="WHEELDOWNMOUSE", value="PRESS", x=x, y=y, ctrl=True)
        TAB["tries"] += 1
        log(f"sidebar tab {ui.active_panel_category!r}, try {TAB['tries']}")
        return "again"
    check("sidebar_tab", ui.active_panel_category == "DiffuMatch", f"{ui.active_panel_category} after {TAB['tries']}")
    return start_run_1


RUN = {"ticks": [], "before": None, "t": 0}


def invoke():
    with override():
        return bpy.ops.diffumatch.match_selected("INVOKE_DEFAULT", method="ini-zoomout-resolvent", transfer_uv=True,
                                                 transfer_color=False, arap=False)


def start_run_1():
    RUN["before"] = names()
    RUN["ticks"] = []
    r = invoke()
    check("run1_started_modal", r == {"RUNNING_MODAL"}, r)
    RUN["t"] = time.time()
    return watch_run_1


def watch_run_1():
    S = state()
    if S.running and S.fraction > 0:
        RUN["ticks"].append(round(S.fraction, 3))
    if len(set(RUN["ticks"])) >= 2 or time.time() - RUN["t"] > 60:
        check("run1_progress_ticks", len(set(RUN["ticks"])) >= 2, RUN["ticks"][:10])
        screenshot("gui_running.png")
        win = bpy.context.window_manager.windows[0]
        win.event_simulate(type="ESC", value="PRESS")
        win.event_simulate(type="ESC", value="RELEASE")
        RUN["t"] = time.time()
        return after_cancel
    return "again"


def after_cancel():
    S = state()
    if S.running and time.time() - RUN["t"] < 10:
        return "again"
    import importlib

    runner = importlib.import_module(MODULE + ".runner")
    check("esc_cancelled", not S.running and "cancelled" in S.message, S.message)
    check("esc_engine_gone", not runner.ACTIVE, list(runner.ACTIVE))
    check("esc_scene_unchanged", names() == RUN["before"], f"{names()} vs {RUN['before']}")
    RUN["ticks"] = []
    r = invoke()
    check("run2_started_modal", r == {"RUNNING_MODAL"}, r)
    RUN["t"] = time.time()
    return watch_run_2


def watch_run_2():
    S = state()
    if S.running:
        if S.fraction > 0:
            RUN["ticks"].append(round(S.fraction, 3))
        if time.time() - RUN["t"] < 120:
            return "again"
    check("run2_progress_ticks", len(set(RUN["ticks"])) >= 2, RUN["ticks"][:10])
    check("run2_finished", "DiffuMatch_UV" in names()[1], f"{S.message} {names()}")
    return screenshot_done


def screenshot_done():
    screenshot("gui_done.png")
    with override():
        bpy.ops.ed.undo()
    check("undo_removes_uv", "DiffuMatch_UV" not in names()[1], names())
    return finish


STEP = {"fn": setup}


def tick():
    try:
        nxt = STEP["fn"]()
    except Exception:
        check("no_exception", False, traceback.format_exc())
        finish()
        return None
    if nxt == "again":
        return 0.1
    if nxt is None:
        return None
    STEP["fn"] = nxt
    return 0.3


def deadline():
    if time.time() - T0 > 240:
        check("timeout", False, "the GUI test took over 240 s")
        finish()
    return 5.0


bpy.app.timers.register(tick, first_interval=2.0)
bpy.app.timers.register(deadline, first_interval=5.0)
