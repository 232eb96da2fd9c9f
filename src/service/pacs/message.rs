//! The DIMSE pieces the listener, the C-GET client and the C-STORE client share: command fields,
//! command P-DATA, the response command set, and the Part 10 head of an instance received in
//! fragments.

use dicom_core::{dicom_value, DataElement, VR};
use dicom_dictionary_std::tags;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN;
use dicom_ul::pdu::{PDataValue, PDataValueType};
use dicom_ul::Pdu;

/// C-STORE-RQ (PS3.7 E.1).
pub const C_STORE_RQ: u16 = 0x0001;
/// C-STORE-RSP.
pub const C_STORE_RSP: u16 = 0x8001;
/// C-GET-RQ.
pub const C_GET_RQ: u16 = 0x0010;
/// C-GET-RSP.
pub const C_GET_RSP: u16 = 0x8010;
/// C-ECHO-RQ.
pub const C_ECHO_RQ: u16 = 0x0030;
/// C-ECHO-RSP.
pub const C_ECHO_RSP: u16 = 0x8030;
/// CommandDataSetType: no data set follows.
pub const NO_DATA_SET: u16 = 0x0101;
/// CommandDataSetType: a data set follows.
pub const DATA_SET: u16 = 0x0000;

/// A command set (Implicit VR Little Endian, as commands always are) in one P-DATA PDU.
pub fn command_pdu(context: u8, command: &InMemDicomObject) -> Pdu {
    let mut data = Vec::new();
    // An in-memory write of a few elements in the command syntax cannot fail.
    let _ = command.write_dataset_with_ts(&mut data, &IMPLICIT_VR_LITTLE_ENDIAN.erased());
    Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: context,
            value_type: PDataValueType::Command,
            is_last: true,
            data,
        }],
    }
}

/// A response (C-ECHO-RSP, C-STORE-RSP) to request `message_id`, in one P-DATA PDU.
pub fn response_pdu(
    context: u8,
    field: u16,
    message_id: u16,
    sop_class: &str,
    sop_instance: Option<&str>,
    status: u16,
) -> Pdu {
    let mut elements = vec![
        DataElement::new(tags::AFFECTED_SOP_CLASS_UID, VR::UI, dicom_value!(Str, sop_class)),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [field])),
        DataElement::new(tags::MESSAGE_ID_BEING_RESPONDED_TO, VR::US, dicom_value!(U16, [message_id])),
        DataElement::new(tags::COMMAND_DATA_SET_TYPE, VR::US, dicom_value!(U16, [NO_DATA_SET])),
        DataElement::new(tags::STATUS, VR::US, dicom_value!(U16, [status])),
    ];
    if let Some(uid) = sop_instance {
        elements.push(DataElement::new(tags::AFFECTED_SOP_INSTANCE_UID, VR::UI, dicom_value!(Str, uid)));
    }
    command_pdu(context, &InMemDicomObject::command_from_element_iter(elements))
}

/// The preamble, `DICM` and file meta group of an instance whose data set (in transfer syntax
/// `ts`) arrives after it in fragments.
pub fn part10_head(sop_class_uid: &str, sop_instance_uid: &str, ts: &str) -> Result<Vec<u8>, String> {
    let meta = FileMetaTableBuilder::new()
        .media_storage_sop_class_uid(sop_class_uid)
        .media_storage_sop_instance_uid(sop_instance_uid)
        .transfer_syntax(ts)
        .build()
        .map_err(|e| e.to_string())?;
    let mut head = vec![0u8; 128];
    head.extend_from_slice(b"DICM");
    meta.write(&mut head).map_err(|e| e.to_string())?;
    Ok(head)
}
