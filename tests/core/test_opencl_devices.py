"""OpenCL device choice: a device whose compiler cannot build a trivial kernel is not
offered (pocl 3.0 on AMD Zen 5: "unknown target CPU 'generic'"), and the message
without a usable device says why. No OpenCL needed: the probe is driven by fakes."""
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.precompute.backends import opencl_backend as ob

cl = pytest.importorskip("pyopencl")


class _Dev:
    def __init__(self, name, ok):
        self.name, self.ok, self.int_ptr = name, ok, id(self)
        self.type = cl.device_type.CPU


class _Plat:
    name = "Fake Platform"

    def __init__(self, devs):
        self.devs, self.int_ptr = devs, id(self)

    def get_devices(self):
        return self.devs


def _fake(monkeypatch, devs):
    plat = _Plat(devs)
    monkeypatch.setattr(cl, "get_platforms", lambda: [plat])
    monkeypatch.setattr(ob, "_probed", {})
    monkeypatch.setattr(ob, "UNUSABLE", {})

    def builds(platform, device):
        key = (platform.int_ptr, device.int_ptr)
        if not device.ok:
            ob.UNUSABLE[ob._label(platform, device)] = "unknown target CPU 'generic'"
        ob._probed[key] = device.ok
        return device.ok
    monkeypatch.setattr(ob, "_builds", builds)


def test_a_device_whose_compiler_fails_is_not_offered(monkeypatch):
    _fake(monkeypatch, [_Dev("broken", False), _Dev("working", True)])
    assert [d.name for _, d in ob.usable_devices()] == ["working"]
    assert ob.devices() == ["working (CPU, Fake Platform)"]


def test_no_usable_device_says_why(monkeypatch):
    _fake(monkeypatch, [_Dev("broken", False)])
    assert ob.devices() == []
    with pytest.raises(CloudInverseError, match="compiler works: broken .*unknown target CPU"):
        ob.OpenCLBackend()


def test_the_probe_builds_on_a_real_device():
    found = ob.usable_devices()
    if not found:
        pytest.skip(f"no usable OpenCL device here: {ob.no_device_reason()}")
    platform, device = found[0]
    assert ob._builds(platform, device)
