"""Images to detections: QR decoding, corner ordering and payload parsing."""
