"""Real-peer check of our DICOM Storage SCP (issue 8): pynetdicom 3.0.4 + pydicom 3.0.2 (+ numpy)
build an X-Ray Angiographic image with its geometry tags and push it, C-ECHO then C-STORE, to the
SCP at 127.0.0.1:<argv[1]>; then the same image as DX For Presentation (stored too) and as CT
Image Storage (a class we do not store: refused with 0x0122 on the promiscuously accepted
context). The script checks the statuses (0x0000, 0x0000, 0x0000, 0x0122) and exits non-zero
otherwise; the Rust test (sim/emulators/tests/peer_dicom.rs) checks what the SCP received.

Image: 64 columns x 48 rows, 16-bit unsigned MONOCHROME2, pixel (u, v) = 7*u + 100*v + 3;
DistanceSourceToDetector 1150, DistanceSourceToPatient 800, ImagerPixelSpacing 0.154\\0.154,
PositionerPrimaryAngle -30.5, PositionerSecondaryAngle 2.0, Explicit VR Little Endian.
"""
import sys

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import (
    CTImageStorage,
    DigitalXRayImageStorageForPresentation,
    ExplicitVRLittleEndian,
    XRayAngiographicImageStorage,
)
from pynetdicom.sop_class import Verification
from pynetdicom import AE

INSTANCE = "2.25.31415926535"


def xa_dataset(sop_class=XRayAngiographicImageStorage, instance=INSTANCE):
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = instance
    ds.StudyInstanceUID = INSTANCE + ".1"
    ds.SeriesInstanceUID = INSTANCE + ".2"
    ds.Modality = "XA"
    ds.PatientName = "Peer^Pynetdicom"
    ds.PatientID = "PEER"
    ds.DistanceSourceToDetector = "1150"
    ds.DistanceSourceToPatient = "800"
    ds.ImagerPixelSpacing = ["0.154", "0.154"]
    ds.PositionerPrimaryAngle = "-30.5"
    ds.PositionerSecondaryAngle = "2.0"
    ds.PositionerType = "CARM"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows = 48
    ds.Columns = 64
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    v, u = np.mgrid[0:48, 0:64]
    ds.PixelData = (7 * u + 100 * v + 3).astype("<u2").tobytes()
    return ds


def main():
    port = int(sys.argv[1])
    ae = AE(ae_title="PYNETDICOM")
    ae.add_requested_context(Verification)
    ae.add_requested_context(XRayAngiographicImageStorage, ExplicitVRLittleEndian)
    ae.add_requested_context(DigitalXRayImageStorageForPresentation, ExplicitVRLittleEndian)
    ae.add_requested_context(CTImageStorage, ExplicitVRLittleEndian)
    assoc = ae.associate("127.0.0.1", port, ae_title="FORAMEN")
    if not assoc.is_established:
        print("association not established", flush=True)
        return 2
    echo = assoc.send_c_echo()
    echo_status = getattr(echo, "Status", None)
    store = assoc.send_c_store(xa_dataset())
    store_status = getattr(store, "Status", None)
    dx = assoc.send_c_store(xa_dataset(DigitalXRayImageStorageForPresentation, INSTANCE + ".5"))
    dx_status = getattr(dx, "Status", None)
    ct = assoc.send_c_store(xa_dataset(CTImageStorage, INSTANCE + ".6"))
    ct_status = getattr(ct, "Status", None)
    assoc.release()
    for name, st in [("echo", echo_status), ("store", store_status), ("dx", dx_status), ("ct", ct_status)]:
        print(f"{name} 0x{st:04X}" if st is not None else f"{name} none", flush=True)
    ok = echo_status == 0x0000 and store_status == 0x0000 and dx_status == 0x0000 and ct_status == 0x0122
    print("PEER OK" if ok else "PEER FAILED", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
